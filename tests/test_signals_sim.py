"""SIGTERM during ``sim collect`` and ``sim eval``: the finished episodes are kept, the command says
what was kept and how to continue, and exits 143 (a scheduler sees a killed job, not a success)."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

FAST = ["--task", "sweep-easy", "--size", "32", "--set", "episode_seconds=0.5"]


def start(args):
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    return subprocess.Popen([sys.executable, "-m", "panoptes.cli.main", *args], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip


def wait_for(pattern_dir: Path, glob: str, proc, timeout=120.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if list(pattern_dir.glob(glob)):
            return
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    raise AssertionError(f"no {glob} in {pattern_dir} after {timeout} s")


def wait_for_committed(out: Path, proc, timeout=120.0):
    """Until the manifest, the commit point of an episode, lists one."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if json.loads((out / "manifest.json").read_text())["n_episodes"] >= 1:
                return
        except (OSError, ValueError, KeyError):
            pass
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    raise AssertionError(f"no episode committed in {out} after {timeout} s")


def test_sigterm_in_sim_collect_keeps_episodes_and_exits_143(tmp_path):
    out = tmp_path / "data"
    proc = start(["sim", "collect", "--out", str(out), "--episodes", "50", "--no-progress", *FAST])
    wait_for_committed(out, proc)
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 143, stderr
    manifest = json.loads((out / "manifest.json").read_text())
    kept = manifest["n_episodes"]
    assert 1 <= kept < 50 and f"interrupted: kept {kept} episode(s)" in stdout
    assert "stopped by SIGTERM" in stderr and "Collect the rest with: panoptes sim collect" in stderr
    assert "Traceback" not in stderr
    assert not list(out.glob(".*.tmp")) and len(list(out.glob("*.tar"))) == kept  # no half episode


def ledger_episodes(out: Path) -> list:
    try:
        return [ep["seed"] for ep in json.loads(next(out.glob("*/partial.json")).read_text())["episodes"]]
    except (OSError, ValueError, KeyError, StopIteration):
        return []


def test_sigterm_in_sim_eval_keeps_finished_rollouts_and_the_same_command_finishes_them(tmp_path):
    """SIGTERM mid-rollout: the finished rollouts are kept in partial.json (their commit point), the
    cut one leaves no video or sheet, and the same command runs only the rest: every episode once."""
    out = tmp_path / "eval"
    command = ["sim", "eval", "--checkpoint", "expert", "--episodes", "4", "--out", str(out), "--mlflow-uri", "", *FAST]
    proc = start(command)
    deadline = time.monotonic() + 120
    while True:  # a rollout committed, and the next one's video being written
        n = len(ledger_episodes(out))
        if n >= 1 and n < 4 and list(out.glob(f"*/episode{n:03d}_*.mp4")):
            break
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.02)
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 143, stderr
    (partial,) = out.glob("*/partial.json")
    kept = ledger_episodes(out)
    n = len(kept)
    assert kept == [100_000 + k for k in range(n)] and 1 <= n < 4
    assert f"kept: {n} finished rollout(s) in {partial}" in stderr
    assert f"continue with: the same command: it keeps those and runs the other {4 - n}" in stderr
    assert "Traceback" not in stderr
    folder = partial.parent
    assert sorted(p.name for p in folder.glob("episode*")) == sorted(
        f"episode{k:03d}_seed{100_000 + k}.{ext}" for k in range(n) for ext in ("mp4", "png")
    )  # nothing of the rollout the signal cut short
    assert not (folder / "result.json").exists()

    again = start(command)
    _, stderr = again.communicate(timeout=240)
    assert again.returncode == 0, stderr
    assert f"{n}/4 rollouts already in {partial}: continuing at seed {100_000 + n}" in stderr
    result = json.loads((folder / "result.json").read_text())
    assert [ep["seed"] for ep in result["episodes"]] == [100_000, 100_001, 100_002, 100_003]
    assert result["config"]["seed"] == 100_000 and result["config"]["episodes"] == 4
    assert not partial.exists()
    assert len(list(folder.glob("episode*.mp4"))) == 4 and len(list(folder.glob("episode*.png"))) == 4


def test_two_sim_evals_into_one_folder_the_second_is_refused_with_the_pid(tmp_path):
    out = tmp_path / "eval"
    command = ["sim", "eval", "--checkpoint", "expert", "--episodes", "50", "--out", str(out), "--mlflow-uri",
               f"sqlite:///{tmp_path}/mlflow.db", "--no-sheets", *FAST]  # fmt: skip
    first = start(command)
    wait_for(out, "*/episode000_*.mp4", first)  # it is writing the folder
    second = start([*command, "--episodes", "1"])  # the same result folder (task, scenario, variant)
    _, stderr = second.communicate(timeout=120)
    first.send_signal(signal.SIGTERM)
    first.communicate(timeout=60)
    assert second.returncode == 2, stderr
    (folder,) = out.iterdir()
    assert f"error: {folder} is being written by another evaluation (pid {first.pid})" in stderr, stderr
    assert "Traceback" not in stderr
    assert not (tmp_path / "mlflow.db").exists()  # the refused one logged nothing (the first was stopped)
