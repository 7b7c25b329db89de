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


def test_sigterm_in_sim_eval_keeps_finished_rollouts_and_exits_143(tmp_path):
    out = tmp_path / "eval"
    proc = start(["sim", "eval", "--checkpoint", "expert", "--episodes", "50", "--out", str(out),
                  "--mlflow-uri", "", *FAST])  # fmt: skip
    wait_for(out, "*/episode*.png", proc)
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 143, stderr
    (partial,) = out.glob("*/partial.json")
    n = len(json.loads(partial.read_text())["episodes"])
    assert n >= 1 and f"kept: {n} finished rollout(s) in {partial}" in stderr
    assert f"continue with: the same command with --seed {100_000 + n} --episodes {50 - n}" in stderr
    assert "Traceback" not in stderr
