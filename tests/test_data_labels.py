"""What a dataset folder says it holds stays true: a reopen with another rate, task, image size or
source is refused by name; validate reports mixed tasks; the importers say per episode what they did
and, after a signal, what they committed; files follow the umask; one missing sample loses one step."""

from __future__ import annotations

import io
import json
import os
import signal
import stat
import subprocess
import sys
import tarfile
import time
from pathlib import Path

import numpy as np
import pytest

from panoptes.data.reader import episode_sources, iter_raw_samples
from panoptes.data.synthetic import write_synthetic_dataset
from panoptes.data.validate import validate_dataset
from panoptes.data.writer import ShardWriter, read_manifest
from panoptes.errors import DataError
from panoptes.robot import get_robot
from release_fixtures import make_release_episodes, write_release_zarr

CAMS = ["head_tip", "head_front"]


@pytest.fixture(scope="module")
def robot():
    return get_robot("robopanoptes")


@pytest.fixture
def dataset(tmp_path, robot):
    root = tmp_path / "data"
    write_synthetic_dataset(root, robot, n_episodes=2, steps=10, image_size=16, cameras=CAMS, seed=0, val_every=2)
    return root


def cli(*argv, **kw) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    return subprocess.run([sys.executable, "-m", "panoptes.cli.main", *argv], env=env, capture_output=True,
                          text=True, timeout=300, **kw)  # fmt: skip


@pytest.mark.parametrize(
    "change, named",
    [
        ({"obs_hz": 30.0}, "obs_hz=10.0"),
        ({"task": "unbox"}, "task="),
        ({"source": "teleop"}, "source="),
        ({"image_size": (32, 32)}, "image_size=[16, 16]"),
    ],
    ids=["rate", "task", "source", "size"],
)
def test_a_reopen_with_other_settings_is_refused_naming_the_difference(dataset, robot, change, named):
    before = (dataset / "manifest.json").read_text()
    header = read_manifest(dataset)
    settings = {"obs_hz": header["obs_hz"], "control_hz": header["control_hz"], "source": header["source"],
                "task": header["task"], **change}  # fmt: skip
    with pytest.raises(DataError, match="holds data written with") as e:
        ShardWriter(dataset, robot=robot, cameras=CAMS, **settings)
    assert named in str(e.value) and str(dataset) in str(e.value)
    assert (dataset / "manifest.json").read_text() == before  # nothing relabelled
    same = {k: v for k, v in settings.items() if k not in change} | {k: header[k] for k in change if k != "image_size"}
    ShardWriter(dataset, robot=robot, cameras=CAMS, **same).close()  # the folder's own settings still open it


def test_sim_collect_of_another_task_into_a_set_is_refused(tmp_path):
    out = tmp_path / "set"
    fast = ["--size", "16", "--set", "episode_seconds=0.3", "--no-progress", "--episodes", "1"]
    r = cli("sim", "collect", "--task", "sweep-easy", "--out", str(out), *fast)
    assert r.returncode == 0, r.stderr
    before = (out / "manifest.json").read_text()
    r = cli("sim", "collect", "--task", "unbox", "--out", str(out), "--size", "16", "--no-progress", "--episodes", "1")
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "task='sweep-easy'" in r.stderr and "task='unbox'" in r.stderr and str(out) in r.stderr
    assert (out / "manifest.json").read_text() == before
    r = cli("sim", "collect", "--task", "sweep-easy", "--out", str(out), *fast[2:], "--size", "24")
    assert r.returncode == 2 and "image_size=[16, 16]" in r.stderr, r.stderr


def test_validate_reports_episodes_of_several_tasks(dataset, robot):
    path = dataset / "manifest.json"
    m = json.loads(path.read_text())
    m["task"] = "sweep"
    m["episodes"][0]["info"]["task"] = "sweep"
    m["episodes"][1]["info"]["task"] = "unbox"
    path.write_text(json.dumps(m))
    report = validate_dataset(dataset, robot, decode=False)
    assert not report.ok
    assert any("several tasks" in p.message and "unbox: 1" in p.message for p in report.problems), report.summary()


@pytest.fixture(scope="module")
def release_zip(robot, tmp_path_factory) -> Path:
    episodes = make_release_episodes(robot, [40, 40, 40, 40], image_size=32, seed=1)
    return write_release_zarr(tmp_path_factory.mktemp("rel") / "sweep.zarr.zip", episodes)


def test_zarr_reimport_at_another_rate_is_refused_and_lines_come_per_episode(release_zip, tmp_path):
    out = tmp_path / "imported"
    r = cli("data", "import", "robopanoptes-zarr", str(release_zip), "--out", str(out))
    assert r.returncode == 0, r.stderr
    lines = [line for line in r.stderr.splitlines() if line.startswith("episode ")]
    assert [line.split(" (")[0] for line in lines] == [f"episode {k}" for k in range(4)], r.stderr  # not a tty
    assert all(": imported, 40 -> 14 steps" in line for line in lines), lines
    before = (out / "manifest.json").read_text()
    r = cli("data", "import", "robopanoptes-zarr", str(release_zip), "--out", str(out), "--obs-hz", "30")
    assert r.returncode == 2 and "obs_hz=10.0" in r.stderr and "obs_hz=30.0" in r.stderr, r.stderr
    r = cli("data", "import", "robopanoptes-zarr", str(release_zip), "--out", str(out), "--task", "unbox")
    assert r.returncode == 2 and "task='sweep'" in r.stderr, r.stderr
    assert (out / "manifest.json").read_text() == before
    assert validate_dataset(out).ok


def test_a_signal_during_an_import_reports_the_committed_episodes(release_zip, tmp_path):
    out = tmp_path / "imported"
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    argv = [sys.executable, "-m", "panoptes.cli.main", "data", "import", "robopanoptes-zarr", str(release_zip),
            "--out", str(out), "--obs-hz", "30"]  # fmt: skip
    proc = subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline:
        try:
            if json.loads((out / "manifest.json").read_text())["n_episodes"] >= 1:
                break
        except (OSError, ValueError, KeyError):
            pass
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.02)
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=120)
    kept = read_manifest(out)["n_episodes"]
    if proc.returncode == 0:
        pytest.skip("the import finished before the signal landed")
    assert proc.returncode == 130, stderr
    assert "nothing was saved yet" not in stderr and "Traceback" not in stderr, stderr
    assert f"kept: {kept} episode(s) imported into {out} now" in stderr, stderr
    assert "continue with: panoptes data import robopanoptes-zarr" in stderr


@pytest.mark.parametrize("umask", [0o022, 0o027])
def test_shards_sidecars_and_manifest_follow_the_umask(tmp_path, robot, umask):
    old = os.umask(umask)
    try:
        write_synthetic_dataset(tmp_path / "d", robot, n_episodes=1, steps=3, image_size=16, cameras=CAMS, seed=0)
    finally:
        os.umask(old)
    files = sorted((tmp_path / "d").iterdir())
    assert {f.suffix for f in files} == {".tar", ".json"}
    for f in files:
        assert stat.S_IMODE(f.stat().st_mode) == 0o666 & ~umask, (f.name, oct(f.stat().st_mode))


def test_one_missing_sample_loses_only_its_step_with_skip_corrupt(dataset):
    shard = dataset / "ep000000.tar"
    gone = "ep000000_000003"
    kept = io.BytesIO()
    with tarfile.open(shard) as src, tarfile.open(fileobj=kept, mode="w") as dst:
        for member in src:
            if not member.name.startswith(gone + "."):
                dst.addfile(member, src.extractfile(member))
    shard.write_bytes(kept.getvalue())
    src = episode_sources(dataset)[0]
    samples = list(iter_raw_samples(src, CAMS, src.length, skip_corrupt=True))
    assert [s.index for s in samples] == list(range(10))
    bad = [s.index for s in samples if s.error is not None]
    assert bad == [3], [(s.index, s.error) for s in samples if s.error]
    assert "ep000000_000003" in str(samples[3].error) and "missing" in str(samples[3].error)
    assert all(s.meta is not None for s in samples if s.index != 3)
    assert np.isfinite(samples[9].meta["joints"]).all()
    with pytest.raises(Exception, match="ep000000_000004.*where 'ep000000_000003' belongs"):
        list(iter_raw_samples(src, CAMS, src.length, skip_corrupt=False))  # without skipping, still an error
