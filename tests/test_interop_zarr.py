"""Importing the RoboPanoptes release's .zarr.zip: fixtures written from docs/formats.md (§1), real files."""

from __future__ import annotations

import json
import math
import zipfile
from pathlib import Path

import numpy as np
import pytest

from panoptes.cli.main import main
from panoptes.data.reader import decode_jpeg, episode_sources, iter_step_chunks
from panoptes.data.validate import validate_dataset
from panoptes.data.writer import read_manifest
from panoptes.interop.robopanoptes_zarr import (
    RELEASE_CAMERAS,
    ImportSettings,
    import_release_dataset,
    interleaved_to_column_major,
    resample_indices,
)
from panoptes.interop.zarr_zip import ZarrFormatError, ZarrZip
from panoptes.robot import get_robot
from release_fixtures import make_release_episodes, write_release_zarr


@pytest.fixture(scope="module")
def robot():
    return get_robot("robopanoptes")


@pytest.fixture(scope="module")
def episodes(robot):
    return make_release_episodes(robot, [14, 10, 8], image_size=32, seed=3)


@pytest.fixture(scope="module")
def release_zip(episodes, tmp_path_factory) -> Path:
    return write_release_zarr(tmp_path_factory.mktemp("rel") / "sweep.zarr.zip", episodes)


def test_zarr_reader_reads_every_array_as_written(release_zip, episodes):
    with ZarrZip(release_zip) as z:
        ends = z.array("meta/episode_ends").read()
        assert ends.tolist() == [14, 24, 32]
        servo = z.array("data/joint_pos").read(11, 27)  # crosses chunk edges (chunks of 14 rows)
        want = np.concatenate([e["joints"] for e in episodes])[11:27] + math.pi
        np.testing.assert_array_equal(servo, want)
        img = z.array("data/camera5_rgb").read(3, 4)[0]
        rgb = episodes[0]["images"][3, 5]
        assert img.shape == (32, 32, 3)
        # JPEG XL at quality 99 is lossy but close; the stored order is BGR
        assert np.abs(img[..., ::-1].astype(int) - rgb).mean() < 3
    with zipfile.ZipFile(release_zip) as zf:
        assert {i.compress_type for i in zf.infolist()} == {zipfile.ZIP_STORED}


def test_interleaved_orientation_matches_the_documented_columns():
    R = np.array([[1.0, 2, 3], [4, 5, 6], [7, 8, 9]])
    stored = R[:, :2].reshape(-1)  # [R00, R01, R10, R11, R20, R21]
    assert stored.tolist() == [1, 2, 4, 5, 7, 8]
    assert interleaved_to_column_major(stored).tolist() == [1, 4, 7, 2, 5, 8]


def test_resample_takes_the_nearest_recorded_step():
    assert resample_indices(10, 30.0, 10.0).tolist() == [0, 3, 6, 9]
    assert resample_indices(7, 30.0, 30.0).tolist() == list(range(7))
    assert resample_indices(11, 30.0, 12.0).tolist() == [0, 2, 5, 8, 10]


def test_import_writes_shards_in_policy_order_model_radians_rgb(release_zip, episodes, robot, tmp_path):
    out = tmp_path / "out"
    report = import_release_dataset(release_zip, out, robot, ImportSettings(obs_hz=10.0), log=lambda m: None)
    assert [e.status for e in report.episodes] == ["imported"] * 3
    assert [e.steps for e in report.episodes] == [5, 4, 3]
    for e in report.episodes:  # MuJoCo's camera poses vs panoptes' FK
        assert e.position_error < 1e-5 and e.rotation_error_deg < 1e-3
    manifest = read_manifest(out)
    assert manifest["cameras"] == list(RELEASE_CAMERAS)
    assert manifest["obs_hz"] == 10.0 and manifest["control_hz"] == 30.0
    assert validate_dataset(out, robot).ok
    src = episode_sources(out)[0]
    chunk = next(iter_step_chunks(src, src.recorded_cameras, decode_batch=8))
    rows = resample_indices(14, 30.0, 10.0)
    np.testing.assert_allclose(chunk.joints, episodes[0]["joints"][rows], atol=1e-6)
    np.testing.assert_allclose(chunk.action, episodes[0]["action"][rows], atol=1e-6)
    img = chunk.images[1][5]  # step 1 = recorded step 3, camera link8_side1
    assert np.abs(img.astype(int) - episodes[0]["images"][rows[1], 5]).mean() < 4  # RGB again, JPEG'd twice
    assert np.abs(img[..., ::-1].astype(int) - episodes[0]["images"][rows[1], 5]).mean() > 20  # not BGR


def test_import_refuses_an_episode_whose_poses_disagree(release_zip, episodes, robot, tmp_path):
    bad = [dict(e) for e in episodes]
    bad[1] = dict(bad[1], ori=bad[1]["ori"][..., [0, 2, 4, 1, 3, 5]])  # column-major: the wrong flattening
    path = write_release_zarr(tmp_path / "bad.zarr.zip", bad)
    report = import_release_dataset(path, tmp_path / "out", robot, log=lambda m: None)
    assert [e.status for e in report.episodes] == ["imported", "refused", "imported"]
    assert "rotation" in report.refused[0].reason and "camera" in report.refused[0].reason
    assert read_manifest(tmp_path / "out")["n_episodes"] == 2


def test_import_resumes_and_skips_what_is_done(release_zip, robot, tmp_path):
    out = tmp_path / "out"

    class Stop(Exception):
        pass

    seen = []

    def progress(n):
        seen.append(n)
        if len(seen) == 7:  # in the middle of the second episode
            raise Stop

    with pytest.raises(Stop):
        import_release_dataset(release_zip, out, robot, progress=progress, log=lambda m: None)
    assert [e["id"] for e in read_manifest(out)["episodes"]] == ["sweep-000000"]
    assert not list(out.glob(".*.tmp"))  # the half episode was discarded
    report = import_release_dataset(release_zip, out, robot, log=lambda m: None)
    assert [e.status for e in report.episodes] == ["skipped", "imported", "imported"]
    assert validate_dataset(out, robot).ok


def _rewrite_zip(src: Path, dst: Path, drop: str | None = None, garble: str | None = None) -> Path:
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for info in zin.infolist():
            data = zin.read(info)
            if info.filename == drop:
                continue
            if info.filename == garble:
                data = b"\x00garbage" + data[8:]
            zout.writestr(info, data)
    return dst


def test_missing_and_corrupt_arrays_name_the_array_and_episode(release_zip, robot, tmp_path):
    no_pos = _rewrite_zip(release_zip, tmp_path / "a.zarr.zip", drop="data/camera_pos/.zarray")
    with pytest.raises(ZarrFormatError, match="data/camera_pos"):
        import_release_dataset(no_pos, tmp_path / "a", robot, log=lambda m: None)
    # chunk 1 of joint_pos holds rows 14..27: episode 1 (rows 14..23)
    garbled = _rewrite_zip(release_zip, tmp_path / "b.zarr.zip", garble="data/joint_pos/1.0")
    with pytest.raises(ZarrFormatError, match=r"episode 1 .*data/joint_pos.*'1\.0'"):
        import_release_dataset(garbled, tmp_path / "b", robot, log=lambda m: None)
    assert read_manifest(tmp_path / "b")["n_episodes"] == 1  # episode 0 was kept
    lost = _rewrite_zip(release_zip, tmp_path / "c.zarr.zip", drop="data/camera7_rgb/20.0.0.0")
    with pytest.raises(ZarrFormatError, match=r"episode 1 step 6: .*data/camera7_rgb.*missing"):
        import_release_dataset(lost, tmp_path / "c", robot, ImportSettings(obs_hz=30.0), log=lambda m: None)


def test_cli_import_info_and_validate(release_zip, tmp_path, capsys):
    out = tmp_path / "shards"
    assert main(["data", "import", "robopanoptes-zarr", str(release_zip), "--out", str(out), "--task", "sweep"]) == 0
    text = capsys.readouterr().out
    assert "frames/s" in text and "0 episode(s) refused" in text
    assert main(["data", "info", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["task"] == "sweep" and info["n_episodes"] == 3 and info["n_steps"] == 12
    assert [e["length"] for e in info["episodes"]] == [5, 4, 3] and info["bytes"] > 0
    assert main(["data", "info", str(out)]) == 0
    assert "episodes: 3" in capsys.readouterr().out
    assert main(["data", "validate", str(out), "--robot", "robopanoptes"]) == 0
    assert "OK" in capsys.readouterr().out
    # damage one image: validate names the shard and the sample, and fails
    shard = out / "sweep-000001.tar"
    blob = bytearray(shard.read_bytes())
    at = blob.find(b"\xff\xd8\xff", 2048)
    blob[at : at + 400] = b"\x00" * 400
    shard.write_bytes(bytes(blob))
    assert main(["data", "validate", str(out)]) == 1
    text = capsys.readouterr().out
    assert "sweep-000001.tar" in text and "sweep-000001_" in text and "BAD" in text


def test_imported_jpegs_decode_to_rgb_of_the_right_size(release_zip, robot, tmp_path):
    import tarfile

    out = tmp_path / "o"
    import_release_dataset(release_zip, out, robot, ImportSettings(obs_hz=30.0), log=lambda m: None)
    with tarfile.open(out / "sweep-000002.tar") as tf:
        names = tf.getnames()
        member = next(n for n in names if n.endswith(".head_tip.jpg"))
        assert decode_jpeg(tf.extractfile(member).read()).shape == (32, 32, 3)
    assert read_manifest(out)["n_steps"] == 32


@pytest.mark.slow  # ~30 s: Lightning start-up and the cache build dominate
def test_imported_release_data_trains_with_the_feature_cache(release_zip, robot, tmp_path):
    from panoptes.config import load_experiment
    from panoptes.training.fit import train

    out = tmp_path / "sweep"
    import_release_dataset(release_zip, out, robot, ImportSettings(obs_hz=30.0), log=lambda m: None)
    experiments = Path(__file__).resolve().parents[1] / "experiments"
    tiny = ["encoder.name=tiny-cnn", "encoder.weights=random", "policy.n_layers=1", "policy.d_model=32",
            "policy.n_heads=2", "policy.d_ff=64", "policy.image_dim=16", "diffusion.inference_steps=2",
            "data.batch_size=4", "data.num_workers=0", "train.max_steps=2", "train.progress_bar=false",
            "optim.warmup_steps=1", "tracking.enabled=false"]  # fmt: skip
    cfg = load_experiment(
        experiments / "sweep" / "whole_body.yaml",
        [
            *tiny,
            f"data.path={out}",
            f"output_dir={tmp_path / 'runs'}",
            "data.feature_cache=true",
            f"data.cache_dir={tmp_path / 'cache'}",
        ],  # fmt: skip
    )
    result = train(cfg)
    assert result.steps == 2 and result.checkpoint.exists()
    assert any((tmp_path / "cache").rglob("*")), "the feature cache was built"


def test_a_missing_codec_extra_says_what_to_install(release_zip, robot, tmp_path, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "imagecodecs", None)  # as if the interop extra were not installed
    with pytest.raises(ImportError, match=r"pip install -e '\.\[interop\]'"):
        import_release_dataset(release_zip, tmp_path / "o", robot, log=lambda m: None)
