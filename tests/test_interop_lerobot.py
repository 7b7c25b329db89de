"""LeRobotDataset v3 out and back in (docs/formats.md §3): real parquet, real H.264 through PyAV."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from panoptes.cli.main import main
from panoptes.data.reader import episode_sources, iter_step_chunks
from panoptes.data.synthetic import write_synthetic_dataset
from panoptes.data.validate import validate_dataset
from panoptes.interop.lerobot import LeRobotFormatError, import_lerobot, validate_lerobot
from panoptes.interop.lerobot_export import export_lerobot
from panoptes.interop.video import VideoReader
from panoptes.robot import get_robot

CAMERAS = ["head_tip", "link4_side1", "top_down"]


@pytest.fixture(scope="module")
def robot():
    return get_robot("robopanoptes")


@pytest.fixture(scope="module")
def shards(robot, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("src") / "shards"
    write_synthetic_dataset(root, robot, 3, [12, 9, 7], 32, CAMERAS, seed=4, dropout=0.2)
    return root


@pytest.fixture(scope="module")
def exported(shards, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("lr") / "lerobot"
    export_lerobot(shards, out)
    return out


def _steps(root: Path):
    out = []
    for src in episode_sources(root):
        for chunk in iter_step_chunks(src, CAMERAS, decode_batch=16):
            out.append((chunk.joints, chunk.action, chunk.camera_valid, np.stack(chunk.images)))
    return [np.concatenate([o[i] for o in out]) for i in range(4)]


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float(10 * np.log10(255.0**2 / mse)) if mse else float("inf")


def test_export_writes_the_v3_layout(exported):
    info = json.loads((exported / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 10 and info["total_frames"] == 28
    assert info["total_episodes"] == 3 and info["splits"] == {"train": "0:3"}
    f = info["features"]
    assert f["observation.state"]["dtype"] == "float32" and f["observation.state"]["names"][0] == "joint0"
    assert f["observation.camera_valid"] == {"dtype": "bool", "shape": [3], "names": CAMERAS}
    assert f["observation.camera_pose"]["shape"] == [27] and f["observation.camera_pose"]["names"][3] == "head_tip.r00"
    assert f["observation.images.head_tip"]["dtype"] == "video" and f["observation.images.head_tip"]["shape"] == [
        32,
        32,
        3,
    ]
    assert not any("/" in n for spec in f.values() for n in (spec["names"] or []))
    data = pq.ParquetFile(exported / "data/chunk-000/file-000.parquet")
    assert data.metadata.num_row_groups == 3 and data.metadata.num_rows == 28
    state_type = data.schema_arrow.field("observation.state").type
    assert state_type.list_size == 9 and str(state_type.value_type) == "float"
    tasks = pd.read_parquet(exported / "meta/tasks.parquet")
    assert tasks.index.name == "task" and tasks.loc["synthetic", "task_index"] == 0
    eps = pq.read_table(exported / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["length"] for e in eps] == [12, 9, 7]
    key = "videos/observation.images.top_down"
    assert [(e[f"{key}/from_timestamp"], e[f"{key}/to_timestamp"]) for e in eps] == [(0.0, 1.2), (1.2, 2.1), (2.1, 2.8)]
    assert eps[1]["dataset_from_index"] == 12 and eps[1]["dataset_to_index"] == 21
    stats = json.loads((exported / "meta/stats.json").read_text())
    assert np.array(stats["observation.images.head_tip"]["mean"]).shape == (3, 1, 1)
    assert set(stats["action"]) >= {"min", "max", "mean", "std", "count", "q01", "q50", "q99"}
    video = VideoReader(exported / "videos/observation.images.link4_side1/chunk-000/file-000.mp4")
    assert video.codec_name == "h264" and video.count() == 28
    video.close()
    assert validate_lerobot(exported).ok


def test_round_trip_is_exact_for_joints_and_close_for_images(shards, exported, robot, tmp_path):
    back = tmp_path / "back"
    report = import_lerobot(exported, back, robot)
    assert report["episodes"] == 3 and report["frames"] == 28
    assert validate_dataset(back, robot).ok
    j0, a0, v0, im0 = _steps(shards)
    j1, a1, v1, im1 = _steps(back)
    assert np.array_equal(j1, j0.astype(np.float32)) and np.array_equal(a1, a0.astype(np.float32))
    assert np.array_equal(v1, v0) and not v0.all()  # the dropout mask came through
    value = psnr(im0, im1)
    print(f"round-trip PSNR {value:.2f} dB")
    assert value >= 35.0
    again = import_lerobot(exported, back, robot)  # resumes: nothing left to do
    assert again["frames"] == 0


def test_import_refuses_unknown_cameras_and_joints_and_a_mapping_fixes_it(exported, robot, tmp_path):
    renamed = tmp_path / "renamed"
    shutil.copytree(exported, renamed)
    info = json.loads((renamed / "meta/info.json").read_text())
    info["features"]["observation.images.cam_high"] = info["features"].pop("observation.images.head_tip")
    (renamed / "meta/info.json").write_text(json.dumps(info))
    for p in (renamed / "videos").iterdir():
        if p.name == "observation.images.head_tip":
            p.rename(p.with_name("observation.images.cam_high"))
    eps = pd.read_parquet(renamed / "meta/episodes/chunk-000/file-000.parquet")
    eps.columns = [c.replace("observation.images.head_tip", "observation.images.cam_high") for c in eps.columns]
    eps.to_parquet(renamed / "meta/episodes/chunk-000/file-000.parquet")
    with pytest.raises(LeRobotFormatError, match=r"cam_high -> cam_high.*Its cameras"):
        import_lerobot(renamed, tmp_path / "x", robot)
    mapping = {"cameras": {"observation.images.cam_high": "head_tip", "observation.images.link4_side1": "link4_side1",
                           "observation.images.top_down": "top_down"}}  # fmt: skip
    (tmp_path / "map.json").write_text(json.dumps(mapping))
    assert (
        main(
            [
                "data",
                "import",
                "lerobot",
                str(renamed),
                "--out",
                str(tmp_path / "y"),
                "--mapping",
                str(tmp_path / "map.json"),
            ]
        )
        == 0
    )
    assert validate_dataset(tmp_path / "y").ok

    info["features"]["observation.state"]["names"][0] = "shoulder_pan"
    (renamed / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(LeRobotFormatError, match=r"unknown: \['shoulder_pan'\]"):
        import_lerobot(renamed, tmp_path / "z", robot, mapping=mapping)


def test_validate_names_the_bad_files(exported, tmp_path, capsys):
    bad = tmp_path / "bad"
    shutil.copytree(exported, bad)
    (bad / "videos/observation.images.top_down/chunk-000/file-000.mp4").unlink()
    t = pq.read_table(bad / "data/chunk-000/file-000.parquet").to_pandas()
    t.loc[15, "timestamp"] = 9.0
    t.to_parquet(bad / "data/chunk-000/file-000.parquet")
    assert main(["data", "validate", str(bad)]) == 1
    text = capsys.readouterr().out
    assert "observation.images.top_down" in text and "missing" in text
    assert "[episode 1]" in text and "timestamps" in text
    assert main(["data", "validate", str(exported)]) == 0


def test_cli_export_and_info(shards, tmp_path, capsys):
    out = tmp_path / "lr"
    assert main(["data", "export", "lerobot", str(shards), "--out", str(out)]) == 0
    capsys.readouterr()
    assert main(["data", "info", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["kind"] == "lerobot" and info["n_episodes"] == 3 and info["n_steps"] == 28 and info["fps"] == 10
    assert info["cameras"] == [f"observation.images.{c}" for c in CAMERAS]
    with pytest.raises(FileExistsError, match="must be new"):
        export_lerobot(shards, out)


def test_interop_check_pins_the_lerobot_the_export_targets(tmp_path):
    """`make interop-check` installs exactly the LeRobot whose v3.0 layout the export writes (formats.md
    §3: LeRobot 0.6.1), into a venv of a Python that can run it (>= 3.12), not whatever pip picks."""
    import shutil
    import subprocess

    from panoptes.interop.lerobot import CODEBASE_VERSION

    if shutil.which("make") is None:
        pytest.skip("make is not installed")
    root = Path(__file__).resolve().parents[1]
    # -n: print the recipe only; a fake venv stands in for the installed one, so nothing is run
    venv = tmp_path / "venv"
    (venv / "bin").mkdir(parents=True)
    (venv / ".installed").write_text("")
    out = subprocess.run(["make", "-n", "-C", str(root), "interop-check", f"VENV={venv}", "LEROBOT_VENV=lr"],
                         capture_output=True, text=True, check=True).stdout  # fmt: skip
    assert CODEBASE_VERSION == "v3.0"
    assert '"lerobot==0.6.1"' in out and "pip install -q lerobot\n" not in out, out
    assert f"{venv}/bin/uv venv -q --python 3.12 lr" in out, out
    assert "sys.version_info < (3, 12)" in out and "not 0.6.1" in out
