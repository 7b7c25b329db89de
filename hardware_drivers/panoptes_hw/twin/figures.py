"""Figures of the twin (commands, not tests): the expert's score through the twin, with the
unchanged teleop stack between the expert leader and the simulated follower, against its score in
``panoptes sim`` on the same seeds; the twin's real-time factor and late ticks at the render size
(``panoptes hw twin --figures``). And a checkpoint through the unchanged ``panoptes rollout`` against
the twin against its ``panoptes sim eval`` score on the same seeds, with the chunk latency and the
actions skipped for it (``panoptes hw twin --figures --checkpoint CKPT``).
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

CLI = [sys.executable, "-m", "panoptes.cli.main"]


@dataclass
class _TwinProcess:
    proc: subprocess.Popen
    lines: list[str]  # its stdout so far: an episode's JSON line as it ends, the stats line at exit

    def stats(self) -> dict:
        return json.loads("".join(self.lines).strip().splitlines()[-1])


def _episodes_done(lines: list[str]) -> int:
    return sum(1 for line in lines if line.startswith('{"episode"'))


@contextmanager
def _twin_process(args: list[str], run_dir: str) -> Iterator[_TwinProcess]:
    """``panoptes hw twin ARGS`` in its own process, as a user runs it (the stack driving it busy-waits
    on the bus as on the robot and must not share an interpreter lock with the simulated servos).
    Yields once its cameras are up in ``run_dir``; on leaving, SIGTERM (the stack is off by then) and
    its stats line is read; on an error it is killed."""
    proc = subprocess.Popen([*CLI, "hw", "twin", *args], stdout=subprocess.PIPE, text=True)
    twin = _TwinProcess(proc, [])
    reader = threading.Thread(target=lambda: twin.lines.extend(proc.stdout), daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 180
        while not Path(run_dir, "cameras.json").exists():
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the twin did not start (exit {proc.poll()})")
            time.sleep(0.2)
        yield twin
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
        reader.join(timeout=5)  # its last line, the stats
    finally:
        if proc.poll() is None:
            proc.kill()


@dataclass(kw_only=True)
class TwinFigures:
    task: str
    seeds: list[int]
    twin_scores: list[float]
    sim_scores: list[float]
    real_time_factor: float
    late_ticks: int
    ticks: int
    frames: int
    size: int
    cameras: int
    wall_s: float
    stack_faults: list[str]

    def lines(self) -> list[str]:
        ratio = np.mean(self.twin_scores) / np.mean(self.sim_scores) if np.mean(self.sim_scores) > 0 else float("nan")
        return [
            json.dumps({"figure": "expert score through the twin", "task": self.task, "seeds": self.seeds,
                        "twin": self.twin_scores, "sim": self.sim_scores, "twin_mean": float(np.mean(self.twin_scores)),
                        "sim_mean": float(np.mean(self.sim_scores)), "ratio": float(ratio)}),
            json.dumps({"figure": "twin real-time factor", "size": f"{self.size}x{self.size}", "cameras": self.cameras,
                        "rtf": round(self.real_time_factor, 3), "late_ticks": self.late_ticks, "ticks": self.ticks,
                        "frames": self.frames, "wall_s": round(self.wall_s, 1),
                        "faults_seen_by_the_stack": self.stack_faults}),
        ]  # fmt: skip


def expert_through_twin(task: str, seeds: list[int], size: int = 96, n_cameras: int | None = None) -> TwinFigures:
    from panoptes.data.writer import ShardWriter
    from panoptes.robot import get_robot
    from panoptes.sim.collect import run_expert_episode
    from panoptes.sim.env import SimConfig, SimRobot
    from panoptes.sim.tasks import get_task
    from panoptes_hw.cameras import CameraConfig, CameraRig, CameraRigConfig
    from panoptes_hw.clock import MonotonicClock
    from panoptes_hw.config import TeleopConfig
    from panoptes_hw.dynamixel import ArmConfig, DynamixelArm, identity_calibration
    from panoptes_hw.teleop import TeleopSession

    robot = get_robot("robopanoptes")
    names = list(robot.camera_names)[: n_cameras if n_cameras is not None else None]
    tmp = tempfile.mkdtemp(prefix="panoptes-twin-figures-")
    sysfs = tempfile.mkdtemp()

    def arm(port: str, name: str) -> DynamixelArm:
        # more retries than on the robot: the twin shares two loaded cores with this process
        c = ArmConfig(name=name, port=port, sysfs_root=sysfs, approach_velocity=2.0, retries=8)
        cal = identity_calibration(arm=name, model=c.model, ticks_per_turn=4096, servo_ids=c.ids,
                                   joint_names=robot.joint_names)  # fmt: skip
        return DynamixelArm(c, robot, cal)

    t0 = time.monotonic()
    run = f"{tmp}/twin"
    args = ["--task", task, "--seed", str(seeds[0]), "--episodes", str(len(seeds)), "--size", str(size),
            "--run-dir", run, "--cameras", str(len(names)), "--linger"]  # fmt: skip
    with _twin_process(args, run) as twin:
        cams = tuple(CameraConfig(name=n, source="twin", device=f"{run}/cameras.json", width=size, height=size)
                     for n in names)  # fmt: skip
        rig = CameraRig(CameraRigConfig(devices=cams, max_age_s=0.5, ready_timeout_s=120.0))
        writer = ShardWriter(f"{tmp}/demos", robot=robot, cameras=names, source="teleop")
        with rig, arm(f"{run}/leader", "leader") as leader, arm(f"{run}/follower", "follower") as follower:
            session = TeleopSession(leader=leader, follower=follower, cameras=rig, writer=writer,
                                    config=TeleopConfig(), clock=MonotonicClock())  # fmt: skip
            session.prepare()
            while twin.proc.poll() is None and _episodes_done(twin.lines) < len(seeds):
                session.run(max_ticks=30)
            session.close()
            faults = list(session.summary.faults)
    stats = twin.stats()  # the arms are off and closed: the twin went
    sim_scores = []
    with SimRobot(get_task(task), SimConfig(width=16, height=16, cameras=("head_tip",))) as env:
        for seed in seeds:
            sim_scores.append(run_expert_episode(env, seed)[0])
    return TwinFigures(
        task=task, seeds=list(seeds), twin_scores=[s["score"] for s in stats["scores"][: len(seeds)]],
        sim_scores=[float(x) for x in sim_scores], real_time_factor=stats["real_time_factor"],
        late_ticks=stats["late_ticks"], ticks=stats["ticks"], frames=stats["frames"], size=size,
        cameras=len(names), wall_s=time.monotonic() - t0, stack_faults=faults,
    )  # fmt: skip


_ROLLOUT_LINE = re.compile(
    r"rollout: (?P<ticks>\d+) ticks, (?P<chunks>\d+) chunks, (?P<skipped>\d+) actions skipped \(latency\), "
    r"velocity limit hit on (?P<vlimit>\d+) ticks(?:; chunk latency p50 (?P<p50>\d+) ms, p95 (?P<p95>\d+) ms)?"
)


@dataclass(kw_only=True)
class PolicyTwinFigures:
    task: str
    checkpoint: str
    seeds: list[int]
    twin_scores: list[float]
    rollouts: list[dict]  # per rollout: its printed figures, or the error it ended with
    sim: dict  # `panoptes sim eval`'s summary on the same seeds
    twin_stats: dict  # the twin's real-time factor, late ticks, ticks, frames
    wall_s: float

    def lines(self) -> list[str]:
        ran = [r for r in self.rollouts if "p50_ms" in r]
        actions_per_chunk = [r["skipped_actions"] / r["chunks"] for r in ran if r["chunks"]]
        return [
            json.dumps({"figure": "policy score through the twin vs panoptes sim eval", "task": self.task,
                        "checkpoint": self.checkpoint, "seeds": self.seeds, "twin": self.twin_scores,
                        "twin_mean": float(np.mean(self.twin_scores)) if self.twin_scores else None,
                        "twin_std": float(np.std(self.twin_scores, ddof=1)) if len(self.twin_scores) > 1 else None,
                        "sim_mean": self.sim.get("score_mean"), "sim_std": self.sim.get("score_std"),
                        "rollouts_ran": len(ran), "rollouts": len(self.rollouts)}),
            json.dumps({"figure": "the rollout stack against the twin",
                        "chunk_p50_ms": [r["p50_ms"] for r in ran], "chunk_p95_ms": [r["p95_ms"] for r in ran],
                        "skipped_actions_per_chunk": [round(x, 2) for x in actions_per_chunk],
                        "T_a_note": "actions skipped because their time had passed when their chunk arrived",
                        "errors": [r["error"] for r in self.rollouts if "error" in r],
                        "twin": self.twin_stats, "wall_s": round(self.wall_s, 1)}),
        ]  # fmt: skip


TWIN_CONFIG = Path(__file__).resolve().parents[2] / "configs" / "twin.yaml"
TWIN_RUN_DIR = "/tmp/panoptes-twin"  # where configs/twin.yaml looks


def policy_through_twin(
    checkpoint: str, task: str, seeds: list[int], *, size: int = 96, duration_s: float = 26.0
) -> PolicyTwinFigures:
    """A checkpoint through the unchanged ``panoptes rollout`` command (``configs/twin.yaml``) against
    ``panoptes hw twin --no-expert``, one rollout per seed (the twin gives each its own episode), then
    ``panoptes sim eval`` of the same checkpoint on the same seeds."""
    if Path(TWIN_RUN_DIR, "cameras.json").exists():
        raise RuntimeError(f"{TWIN_RUN_DIR}/cameras.json exists: is another twin running? Stop it first.")
    t0 = time.monotonic()
    args = ["--task", task, "--seed", str(seeds[0]), "--episodes", str(len(seeds)), "--size", str(size),
            "--no-expert", "--linger"]  # fmt: skip
    rollouts: list[dict] = []
    with _twin_process(args, TWIN_RUN_DIR) as twin:
        for seed in seeds:
            done = subprocess.run(
                [*CLI, "rollout", "--config", str(TWIN_CONFIG), "--checkpoint", str(checkpoint),
                 "--duration", str(duration_s)],
                stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=duration_s + 180,
            )  # fmt: skip
            m = _ROLLOUT_LINE.search(done.stderr)
            row: dict = {"seed": seed, "exit": done.returncode}
            if m:
                row.update(ticks=int(m["ticks"]), chunks=int(m["chunks"]), skipped_actions=int(m["skipped"]),
                           velocity_limited=int(m["vlimit"]))  # fmt: skip
                if m["p50"]:
                    row.update(p50_ms=int(m["p50"]), p95_ms=int(m["p95"]))
            errors = [x for x in done.stderr.splitlines() if x.startswith("error:")]
            if errors or done.returncode != 0:
                row["error"] = errors[-1] if errors else done.stderr.strip().splitlines()[-1:]
            rollouts.append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)
    stats = twin.stats()
    with tempfile.TemporaryDirectory(prefix="panoptes-twin-sim-eval-") as out:
        ev = subprocess.run(
            [*CLI, "sim", "eval", "--checkpoint", str(checkpoint), "--task", task, "--episodes", str(len(seeds)),
             "--seed", str(seeds[0]), "--scenario", "nominal", "--out", out, "--mlflow-uri", "", "--no-sheets"],
            capture_output=True, text=True,
        )  # fmt: skip
        if ev.returncode != 0:
            raise RuntimeError(f"panoptes sim eval failed: {ev.stderr.strip().splitlines()[-1:]}")
        sim = json.loads(ev.stdout[ev.stdout.index("{") :])
    return PolicyTwinFigures(
        task=task, checkpoint=str(checkpoint), seeds=list(seeds),
        twin_scores=[s["score"] for s in stats["scores"][: len(seeds)]], rollouts=rollouts, sim=sim,
        twin_stats={k: stats[k] for k in ("real_time_factor", "late_ticks", "ticks", "frames")},
        wall_s=time.monotonic() - t0,
    )  # fmt: skip
