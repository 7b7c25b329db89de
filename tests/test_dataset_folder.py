"""One dataset folder, one writer: an OS lock, stray files, lost sidecars, damaged caches, and
collection workers that die with their parent."""

import json
import logging
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from panoptes.data.schema import Frame, StepRecord
from panoptes.data.validate import validate_dataset
from panoptes.data.writer import MANIFEST, ShardWriter, read_manifest
from panoptes.errors import BusyError, DataError
from panoptes.robot import get_robot

CAMS = ["head_tip"]


@pytest.fixture(scope="module")
def robot():
    return get_robot("robopanoptes")


def write_episode(w, n_steps=3):
    with w.episode() as ep:
        for i in range(n_steps):
            img = np.full((8, 8, 3), 10 * i, np.uint8)
            q = np.full(w.n_joints, 0.01 * i + 0.1 * w.n_episodes)
            ep.add(StepRecord(episode_id=ep.episode_id, index=i, timestamp=0.1 * i,
                              frames=(Frame(camera="head_tip", timestamp=0.1 * i, image=img),), joints=q, action=q))  # fmt: skip
    return ep.episode_id


# A second process that writes episodes slowly into the same folder (the first `sim collect`).
HOLDER = textwrap.dedent(
    """
    import sys, time
    sys.path.insert(0, sys.argv[3])
    from test_dataset_folder import write_episode
    from panoptes.data.writer import ShardWriter
    from panoptes.robot import get_robot
    w = ShardWriter(sys.argv[1], robot=get_robot("robopanoptes"), cameras=["head_tip"])
    for _ in range(int(sys.argv[2])):
        write_episode(w)
        print("wrote", flush=True)
        time.sleep(0.3)
    print("done", flush=True)
    time.sleep(60)
    """
)


def start_holder(root, episodes):
    proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(root), str(episodes), str(Path(__file__).parent)],
                            stdout=subprocess.PIPE, text=True)  # fmt: skip
    assert proc.stdout.readline().strip() == "wrote"  # it holds the folder now
    return proc


def test_a_second_writer_is_refused_naming_the_holder_and_nothing_is_lost(robot, tmp_path):
    holder = start_holder(tmp_path, 3)
    try:
        with pytest.raises(BusyError, match=f"another process \\(pid {holder.pid}\\)"):
            ShardWriter(tmp_path, robot=robot, cameras=CAMS)
        assert [holder.stdout.readline().strip() for _ in range(3)] == ["wrote", "wrote", "done"]
        with pytest.raises(BusyError):  # still held while the writer lives
            ShardWriter(tmp_path, robot=robot, cameras=CAMS)
    finally:
        holder.send_signal(signal.SIGKILL)  # the kernel drops the lock with the process
        holder.wait()
    w = ShardWriter(tmp_path, robot=robot, cameras=CAMS)
    write_episode(w)
    m = read_manifest(tmp_path)
    assert [e["id"] for e in m["episodes"]] == ["ep000000", "ep000001", "ep000002", "ep000003"]
    assert validate_dataset(tmp_path, robot).ok  # manifest, sidecars and shards agree
    w.close()


def test_writers_in_one_process_share_the_folder(robot, tmp_path):
    a = ShardWriter(tmp_path, robot=robot, cameras=CAMS)
    with a.episode() as ep:  # a second writer of this process must not sweep this episode's temp file
        b = ShardWriter(tmp_path, robot=robot, cameras=CAMS)
        ep.add(StepRecord(episode_id=ep.episode_id, index=0, timestamp=0.0, joints=np.zeros(9), action=np.zeros(9),
                          frames=(Frame(camera="head_tip", timestamp=0.0, image=np.zeros((8, 8, 3), np.uint8)),)))  # fmt: skip
    assert (tmp_path / "ep000000.tar").exists()
    a.close(), b.close()


def test_stray_json_files_are_named_and_ignored(robot, tmp_path, caplog):
    w = ShardWriter(tmp_path, robot=robot, cameras=CAMS)
    write_episode(w)
    w.close()
    (tmp_path / "notes.json").write_text('{"operator": "ann"}')
    (tmp_path / "broken.json").write_text("x")
    with caplog.at_level(logging.WARNING):
        w = ShardWriter(tmp_path, robot=robot, cameras=CAMS)
    write_episode(w)
    assert [e["id"] for e in read_manifest(tmp_path)["episodes"]] == ["ep000000", "ep000001"]
    assert f"{tmp_path / 'notes.json'} is not an episode sidecar" in caplog.text
    assert f"{tmp_path / 'broken.json'} is not an episode sidecar" in caplog.text
    w.close()


def test_a_deleted_sidecar_is_rebuilt_from_its_shard(robot, tmp_path):
    w = ShardWriter(tmp_path, robot=robot, cameras=CAMS)
    for _ in range(3):
        write_episode(w)
    w.close()
    before = read_manifest(tmp_path)
    original = json.loads((tmp_path / "ep000001.json").read_text())
    (tmp_path / "ep000001.json").unlink()
    w = ShardWriter(tmp_path, robot=robot, cameras=CAMS)
    assert write_episode(w) == "ep000003"  # not a FileExistsError on ep000002
    after = read_manifest(tmp_path)
    assert [e["id"] for e in after["episodes"]] == ["ep000000", "ep000001", "ep000002", "ep000003"]
    rebuilt = json.loads((tmp_path / "ep000001.json").read_text())
    assert rebuilt["joints"] == original["joints"]
    assert rebuilt["entry"]["info"]["sidecar_rebuilt"] is True
    assert rebuilt["entry"]["split"] == before["episodes"][1]["split"]
    assert validate_dataset(tmp_path, robot).ok
    w.close()


def test_an_unreadable_shard_without_sidecar_is_reported_and_kept(robot, tmp_path, caplog):
    w = ShardWriter(tmp_path, robot=robot, cameras=CAMS)
    for _ in range(3):
        write_episode(w)
    w.close()
    shard = tmp_path / "ep000001.tar"
    shard.write_bytes(shard.read_bytes()[:700])  # truncated inside the first member
    (tmp_path / "ep000001.json").unlink()
    with caplog.at_level(logging.WARNING):
        w = ShardWriter(tmp_path, robot=robot, cameras=CAMS)
    assert w.unreadable == ["ep000001.tar"] and shard.exists()
    assert f"{shard} has no sidecar and cannot be read" in caplog.text
    assert write_episode(w) == "ep000003"  # its id is not reused
    assert [e["id"] for e in read_manifest(tmp_path)["episodes"]] == ["ep000000", "ep000002", "ep000003"]
    w.close()


def test_broken_manifest_and_nan_statistics_name_the_file(robot, tmp_path):
    w = ShardWriter(tmp_path, robot=robot, cameras=CAMS)
    write_episode(w)
    w.close()
    path = tmp_path / MANIFEST
    good = json.loads(path.read_text())
    path.write_text("{broken")
    with pytest.raises(DataError, match=f"{path}: the dataset manifest is not valid JSON \\(line 1"):
        read_manifest(tmp_path)
    good["stats"]["joints"]["min"][2] = float("nan")
    path.write_text(json.dumps(good))
    with pytest.raises(DataError, match=f"{path}: stats.joints.min\\[2\\] is nan"):
        read_manifest(tmp_path)
    ShardWriter(tmp_path, robot=robot, cameras=CAMS).close()  # the writer rebuilds it from the sidecars
    assert read_manifest(tmp_path)["stats"]["joints"]["min"][2] == pytest.approx(0.0)


def test_a_damaged_feature_cache_entry_is_rebuilt(tmp_path, caplog):
    from panoptes.config import ExperimentConfig
    from panoptes.data.features import CacheSettings, build_feature_cache
    from panoptes.data.synthetic import write_synthetic_dataset
    from panoptes.encoders.base import build_encoder

    robot = get_robot("robopanoptes")
    write_synthetic_dataset(tmp_path / "d", robot, n_episodes=2, steps=6, image_size=32, cameras=CAMS, seed=0)
    cfg = ExperimentConfig(name="t")
    cfg.encoder.name, cfg.encoder.weights = "tiny-cnn", "random"
    encoder = build_encoder(cfg.encoder)
    settings = CacheSettings(cameras=tuple(CAMS))
    first = build_feature_cache(tmp_path / "d", encoder, settings, cache_dir=tmp_path / "c")
    features = first.episodes[1].path / "features.npy"
    good = np.load(features)
    features.write_bytes(features.read_bytes()[:200])  # truncated
    with caplog.at_level(logging.WARNING):
        again = build_feature_cache(tmp_path / "d", encoder, settings, cache_dir=tmp_path / "c")
    assert again.built == [first.episodes[1].episode_id] and again.reused == [first.episodes[0].episode_id]
    assert f"{features} is truncated or damaged" in caplog.text
    np.testing.assert_array_equal(np.load(features), good)


PARENT = textwrap.dedent(
    """
    import multiprocessing as mp, time
    from panoptes.processes import die_with_parent
    def pid(_):
        import os
        time.sleep(0.2)
        return os.getpid()
    def busy(_):
        time.sleep(60)  # a long episode: an idle worker would notice the parent's death on its pipe
    if __name__ == "__main__":
        pool = mp.get_context("spawn").Pool(2, initializer=INIT)
        print(" ".join(map(str, sorted(set(pool.map(pid, range(8)))))), flush=True)
        pool.map_async(busy, range(2), chunksize=1)
        time.sleep(1.0)
        print("busy", flush=True)
        time.sleep(120)
    """
)


def test_pool_workers_die_with_a_killed_parent(tmp_path):
    script = tmp_path / "parent.py"
    script.write_text(PARENT.replace("INIT", "die_with_parent"))
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    workers = [int(p) for p in parent.stdout.readline().split()]
    assert workers and parent.pid not in workers
    assert parent.stdout.readline().strip() == "busy"  # both workers are inside a task
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    deadline = time.monotonic() + 3.0
    alive = workers
    while alive and time.monotonic() < deadline:
        time.sleep(0.05)
        alive = [p for p in workers if Path(f"/proc/{p}").exists() and "Z" not in _state(p)]
    assert alive == [], f"workers {alive} outlived their parent"


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return "Z"


def test_collect_workers_ask_to_die_with_their_parent():
    import inspect

    from panoptes.sim import collect

    assert "die_with_parent()" in inspect.getsource(collect._worker_init)


def test_a_signal_between_the_shard_and_the_manifest_waits_for_the_manifest(robot, tmp_path, monkeypatch):
    """SIGTERM lands right after the shard's rename: the manifest is still written before it acts."""
    import os as real_os

    from panoptes import signals
    from panoptes.data import writer as writer_module

    replace = real_os.replace

    def replace_then_sigterm(src, dst):
        replace(src, dst)
        if str(dst).endswith(".tar"):
            real_os.kill(real_os.getpid(), signal.SIGTERM)

    w = ShardWriter(tmp_path, robot=robot, cameras=CAMS)
    monkeypatch.setattr(writer_module.os, "replace", replace_then_sigterm)
    with pytest.raises(signals.Interrupted) as stopped, signals.handle_signals():
        write_episode(w)
    monkeypatch.undo()
    assert stopped.value.signum == signal.SIGTERM
    assert read_manifest(tmp_path)["n_episodes"] == 1  # the episode was committed whole before the stop


def test_an_episode_missing_from_the_manifest_is_adopted_and_said_so(robot, tmp_path, caplog):
    """A writer SIGKILLed between shard and manifest: the next open adopts the episode and logs it."""
    w = ShardWriter(tmp_path, robot=robot, cameras=CAMS)
    write_episode(w)
    before = (tmp_path / MANIFEST).read_text()
    write_episode(w)
    w.close()
    (tmp_path / MANIFEST).write_text(before)  # the state a kill after the second rename leaves
    with caplog.at_level(logging.WARNING):
        w2 = ShardWriter(tmp_path, robot=robot, cameras=CAMS)
    assert w2.n_episodes == 2 and read_manifest(tmp_path)["n_episodes"] == 2
    assert "episode ep000001 was committed but is not in the manifest" in caplog.text
