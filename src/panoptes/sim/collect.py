"""Scripted demonstrations through the framework's one writer (``panoptes.data.writer.ShardWriter``).

Control at 30 Hz, observations at 10 Hz, as on the robot: every third control tick is a step record
with every camera any observation variant needs (the 21 body cameras and the top-down camera), the
follower's joints and the expert's target (the "leader" action). Each episode is committed whole;
Ctrl-C discards only the episode in progress.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from panoptes.data.schema import StepRecord
from panoptes.data.writer import ShardWriter
from panoptes.sim.env import SimConfig, SimRobot


@dataclass(frozen=True, kw_only=True)
class CollectConfig:
    task: str = "sweep"
    episodes: int = 10
    out: str = "data/sweep"
    seed: int = 0  # episode k uses seed + k
    width: int = 96
    height: int = 96
    task_overrides: dict[str, Any] = field(default_factory=dict)
    jpeg_quality: int = 90
    min_score: float | None = None  # discard expert episodes that score below this
    progress: bool = True
    workers: int = 1  # processes simulating episodes; the main process writes them in seed order

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes}")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")


@dataclass
class CollectSummary:
    committed: int = 0
    discarded: int = 0
    interrupted: bool = False
    steps: int = 0
    scores: list[float] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def episodes_per_minute(self) -> float:
        return 60.0 * (self.committed + self.discarded) / self.seconds if self.seconds else 0.0


def run_expert_episode(env: SimRobot, seed: int, record=None, episode_id: str = "") -> tuple[float, int]:
    """One expert episode from ``seed``; with ``record`` (callable taking a StepRecord) every
    observation step is recorded. Returns (score, number of recorded steps)."""
    env.reset(seed)
    task = env.task
    expert = task.make_expert(np.random.default_rng(seed + 7919))
    expert.reset(env.model, env.data, env.read_joints().position)
    per_obs = round(env.config.control_hz / env.config.obs_hz)
    n_ticks = int(round(task.episode_seconds * env.config.control_hz))
    index = 0
    for tick in range(n_ticks):
        target = expert.act(env.model, env.data)
        if record is not None and tick % per_obs == 0:
            state = env.read_joints()
            record(
                StepRecord(
                    episode_id=episode_id,
                    index=index,
                    timestamp=state.timestamp,
                    frames=tuple(env.latest_frames()),
                    joints=state.position,
                    action=np.clip(target, env.robot.joint_limits[:, 0], env.robot.joint_limits[:, 1]),
                )
            )
            index += 1
        env.command_joints(target)
        env.step_control()
        if expert.done:
            break
    return env.score().score, index


def collect(cfg: CollectConfig) -> CollectSummary:
    from panoptes.sim.backend import default_gl
    from panoptes.sim.tasks import get_task

    default_gl()

    task = get_task(cfg.task, **cfg.task_overrides)
    env = SimRobot(task, SimConfig(width=cfg.width, height=cfg.height))
    writer = ShardWriter(
        Path(cfg.out),
        robot=env.robot,
        cameras=list(env.camera_names),
        obs_hz=env.config.obs_hz,
        control_hz=env.config.control_hz,
        source="sim",
        task=cfg.task,
        jpeg_quality=cfg.jpeg_quality,
    )
    summary = CollectSummary()
    bar = _progress(cfg)
    start = time.perf_counter()
    pool = None
    try:
        if cfg.workers > 1:
            env.close()
            pool, results = _worker_results(cfg)
        for k in range(cfg.episodes):
            seed = cfg.seed + k
            recorder = writer.episode()
            try:
                if pool is None:
                    score, steps = run_expert_episode(env, seed, recorder.add, recorder.episode_id)
                else:
                    got_seed, score, records = next(results)
                    assert got_seed == seed, (got_seed, seed)
                    for r in records:
                        recorder.add(_with_episode_id(r, recorder.episode_id))
                    steps = len(records)
            except BaseException:
                recorder.discard()
                raise
            summary.scores.append(score)
            if cfg.min_score is not None and score < cfg.min_score:
                recorder.discard()
                summary.discarded += 1
            else:
                recorder.commit(info={"seed": seed, "task": cfg.task, "expert_score": score,
                                      "task_overrides": dict(cfg.task_overrides), "render": [cfg.width, cfg.height]})  # fmt: skip
                summary.committed += 1
                summary.steps += steps
            if bar is not None:
                bar.update(1)
                bar.set_postfix(score=f"{np.mean(summary.scores):.2f}", kept=summary.committed)
    except KeyboardInterrupt:
        summary.interrupted = True
    finally:
        summary.seconds = time.perf_counter() - start
        if bar is not None:
            bar.close()
        if pool is not None:
            pool.terminate()
            pool.join()
        env.close()
    return summary


# ---- parallel collection: episodes simulated in worker processes, written here by the one writer ----

_WORKER_ENV: SimRobot | None = None


def _worker_results(cfg: CollectConfig):
    import multiprocessing as mp

    # "spawn": a forked child must not inherit the parent's GL state.
    pool = mp.get_context("spawn").Pool(cfg.workers, initializer=_worker_init, initargs=(cfg,))
    seeds = [cfg.seed + k for k in range(cfg.episodes)]
    return pool, pool.imap(_worker_episode, seeds)  # in seed order, so datasets do not depend on timing


def _worker_init(cfg: CollectConfig) -> None:
    import signal

    from panoptes.sim.tasks import get_task

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    global _WORKER_ENV
    _WORKER_ENV = SimRobot(get_task(cfg.task, **cfg.task_overrides), SimConfig(width=cfg.width, height=cfg.height))


def _worker_episode(seed: int) -> tuple[int, float, list[StepRecord]]:
    records: list[StepRecord] = []
    score, _ = run_expert_episode(_WORKER_ENV, seed, records.append, "pending")
    return seed, score, records


def _with_episode_id(r: StepRecord, episode_id: str) -> StepRecord:
    return StepRecord(episode_id=episode_id, index=r.index, timestamp=r.timestamp, frames=r.frames, joints=r.joints,
                      action=r.action)  # fmt: skip


def _progress(cfg: CollectConfig):
    if not cfg.progress:
        return None
    from tqdm import tqdm

    return tqdm(total=cfg.episodes, desc=f"collect {cfg.task}", unit="episode")
