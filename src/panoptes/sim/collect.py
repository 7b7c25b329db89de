"""Scripted demonstrations through the framework's one writer (``panoptes.data.writer.ShardWriter``).

Control at 30 Hz, observations at 10 Hz, as on the robot: every third control tick is a step record
with every camera any observation variant needs (the 21 body cameras and the top-down camera), the
follower's joints and the expert's target (the "leader" action). Each episode is committed whole;
Ctrl-C discards only the episode in progress.

``action_noise`` (DART, Laskey et al. 2017): the *executed* target is the expert's plus a slowly varying
perturbation (an Ornstein-Uhlenbeck process per joint, std ``action_noise`` rad, correlation time
``noise_tau_s``), while the *recorded* action stays the expert's own target. The demonstrations then
visit states a little off the expert's path and say how to get back, which is what a policy needs
once its own small errors move the robot there.
"""

from __future__ import annotations

import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from panoptes import procfs, signals, threads
from panoptes.data.schema import StepRecord
from panoptes.data.writer import ShardWriter
from panoptes.errors import ConfigError, UserError
from panoptes.robot.registry import get_robot
from panoptes.sim.env import SimConfig, SimRobot
from panoptes.sim.experts import make_expert


@dataclass(frozen=True, kw_only=True)
class CollectConfig:
    task: str = "sweep"
    robot: str = "robopanoptes"  # a registered robot or a layout file (panoptes.robot.get_robot)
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
    action_noise: float = 0.0  # rad: std of the perturbation of the executed target (DART); 0: none
    noise_tau_s: float = 0.4  # correlation time of that perturbation
    episode_timeout_s: float | None = None  # workers: longest wait for one episode; None: from its length
    worker_start_s: float = 180.0  # added to the wait for the first episode: the workers start (spawn, GL)

    def episode_deadline(self, episode_seconds: float) -> float:
        """Seconds to wait for a worker's next episode: generous (a loaded machine simulates slower than
        real time, and a worker's first episode includes its start), but not forever."""
        if self.episode_timeout_s is not None:
            return self.episode_timeout_s
        return 300.0 + 30.0 * episode_seconds

    def __post_init__(self) -> None:
        if self.action_noise < 0 or self.noise_tau_s <= 0:
            raise ConfigError(
                f"action_noise must be >= 0 and noise_tau_s > 0, got {self.action_noise}, {self.noise_tau_s}"
            )
        if self.episodes < 1:
            raise ConfigError(f"--episodes must be >= 1, got {self.episodes}")
        if self.workers < 1:
            raise ConfigError(f"--workers must be >= 1, got {self.workers}")
        if self.episode_timeout_s is not None and not self.episode_timeout_s > 0:
            raise ConfigError(f"--episode-timeout must be > 0 seconds, got {self.episode_timeout_s}")


@dataclass
class CollectSummary:
    committed: int = 0
    discarded: int = 0
    interrupted: bool = False
    signum: int | None = None  # the signal that interrupted it (SIGINT for a plain Ctrl-C)
    steps: int = 0
    scores: list[float] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def episodes_per_minute(self) -> float:
        return 60.0 * (self.committed + self.discarded) / self.seconds if self.seconds else 0.0


class ActionNoise:
    """An Ornstein-Uhlenbeck perturbation per joint, sampled once per control tick."""

    def __init__(self, n: int, std: float, tau_s: float, dt: float, rng: np.random.Generator) -> None:
        self.std, self.rng = float(std), rng
        self.decay = float(np.exp(-dt / tau_s))
        self.value = rng.normal(0.0, self.std, n) if self.std > 0 else np.zeros(n)

    def step(self) -> np.ndarray:
        if self.std > 0:
            kick = self.rng.normal(0.0, self.std * np.sqrt(1.0 - self.decay**2), self.value.shape)
            self.value = self.decay * self.value + kick
        return self.value


class ExpertEpisode:
    """The scripted expert in control of ``env``, one control tick at a time, from the state
    ``env.reset(seed)`` left: each ``tick`` asks the expert for its target, commands it (plus the DART
    perturbation, if any) and steps one control period. ``over`` once the expert's script has ended
    or the episode's time is up. ``run_expert_episode`` is this loop; the Gymnasium environment runs it
    one observation period at a time."""

    def __init__(self, env: SimRobot, seed: int, action_noise: float = 0.0, noise_tau_s: float = 0.4) -> None:
        self.env = env
        self.limits = env.robot.joint_limits
        self.noise = ActionNoise(env.robot.n_joints, action_noise, noise_tau_s, 1.0 / env.config.control_hz,
                                 np.random.default_rng([seed, 104729]))  # fmt: skip
        self.expert = make_expert(env.task, np.random.default_rng(seed + 7919))
        self.expert.reset(env.model, env.data, env.read_joints().position)
        self.per_obs = round(env.config.control_hz / env.config.obs_hz)
        self.n_ticks = int(round(env.task.episode_seconds * env.config.control_hz))
        self.ticks = 0

    @property
    def over(self) -> bool:
        return self.expert.done or self.ticks >= self.n_ticks

    def tick(self, observe: Callable[[np.ndarray], None] | None = None) -> None:
        """One control tick. ``observe(action)`` is called at each observation tick, before the command,
        with the expert's own target inside the joint limits (the recorded action)."""
        threads.govern()  # follow the other processes' load (cheap when not due)
        env, limits = self.env, self.limits
        target = self.expert.act(env.model, env.data)
        if observe is not None and self.ticks % self.per_obs == 0:
            observe(np.clip(target, limits[:, 0], limits[:, 1]))
        executed = target + self.noise.step()
        env.command_joints(np.clip(executed, limits[:, 0], limits[:, 1]))
        env.step_control()
        self.ticks += 1


def run_expert_episode(
    env: SimRobot, seed: int, record=None, episode_id: str = "", action_noise: float = 0.0, noise_tau_s: float = 0.4
) -> tuple[float, int]:
    """One expert episode from ``seed``; with ``record`` (callable taking a StepRecord) every
    observation step is recorded. With ``action_noise`` the executed target is perturbed (DART) and
    the recorded action is still the expert's. Returns (score, number of recorded steps)."""
    env.reset(seed)
    episode = ExpertEpisode(env, seed, action_noise, noise_tau_s)
    index = 0

    def observe(action: np.ndarray) -> None:
        nonlocal index
        state = env.read_joints()
        record(StepRecord(episode_id=episode_id, index=index, timestamp=state.timestamp,
                          frames=tuple(env.latest_frames()), joints=state.position, action=action))  # fmt: skip
        index += 1

    while not episode.over:
        episode.tick(observe if record is not None else None)
    return env.score().score, index


def collect(cfg: CollectConfig) -> CollectSummary:
    from panoptes.sim.backend import default_gl
    from panoptes.sim.tasks import get_task

    default_gl()
    threads.configure(why="collection")  # the free cores, unless chosen already

    task = get_task(cfg.task, **cfg.task_overrides)
    env = SimRobot(task, SimConfig(width=cfg.width, height=cfg.height), get_robot(cfg.robot))
    writer = ShardWriter(
        Path(cfg.out),
        robot=env.robot,
        cameras=list(env.camera_names),
        obs_hz=env.config.obs_hz,
        control_hz=env.config.control_hz,
        source="sim",
        task=cfg.task,
        image_size=(cfg.height, cfg.width),
        jpeg_quality=cfg.jpeg_quality,
    )
    summary = CollectSummary()
    bar = _progress(cfg)
    start = time.perf_counter()
    pool = None
    try:
        if cfg.workers > 1:
            env.close()
            pool = EpisodeWorkers(cfg)
            first = set(range(cfg.seed, cfg.seed + cfg.workers))  # each worker's first: it starts too
            wait = cfg.episode_deadline(task.episode_seconds)
            results = pool.results([cfg.seed + k for k in range(cfg.episodes)],
                                   lambda s: wait + (cfg.worker_start_s if s in first else 0.0))  # fmt: skip
        for k in range(cfg.episodes):
            seed = cfg.seed + k
            recorder = writer.episode()
            try:
                if pool is None:
                    score, steps = run_expert_episode(env, seed, recorder.add, recorder.episode_id,
                                                      cfg.action_noise, cfg.noise_tau_s)  # fmt: skip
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
                with signals.held():  # the count must agree with the manifest whenever a signal lands
                    recorder.commit(info={"seed": seed, "task": cfg.task, "expert_score": score,
                                          "task_overrides": dict(cfg.task_overrides), "render": [cfg.width, cfg.height],
                                          "action_noise": cfg.action_noise, "noise_tau_s": cfg.noise_tau_s})  # fmt: skip
                    summary.committed += 1
                    summary.steps += steps
            if bar is not None:
                bar.update(1)
                bar.set_postfix(score=f"{np.mean(summary.scores):.2f}", kept=summary.committed)
    except KeyboardInterrupt as e:
        summary.interrupted = True
        summary.signum = getattr(e, "signum", signal.SIGINT)
    except UserError as e:  # a full disk, a stalled worker: say what is kept
        kept = f"the {summary.committed} episode(s) committed before are kept in {cfg.out}"
        e.hint = f"{e.hint}; {kept}" if e.hint else kept
        raise
    finally:
        summary.seconds = time.perf_counter() - start
        if bar is not None:
            bar.close()
        if pool is not None:
            pool.stop()
        env.close()
    return summary


# ---- parallel collection: episodes simulated in worker processes, written here by the one writer ----

_WORKER_ENV: SimRobot | None = None
_WORKER_NOISE: tuple[float, float] = (0.0, 0.4)


class StalledWorker(UserError, TimeoutError):
    """A collection worker did not deliver its episode within the deadline."""


class EpisodeWorkers:
    """Worker processes simulating episodes, one seed at a time each, over a pipe of their own.

    Not ``multiprocessing.Pool``: its workers share one task queue behind a lock that an idle worker
    holds while it waits, so a worker stopped (SIGSTOP) or killed there deadlocks ``Pool.terminate``
    and the interpreter's exit. Here nothing is shared: a worker that stops answering is named after
    the episode's deadline and SIGKILLed with the others, and the command ends."""

    def __init__(self, cfg: CollectConfig) -> None:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")  # a forked child must not inherit the parent's GL state
        self.procs, self.conns = [], []
        for _ in range(cfg.workers):
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_worker_main, args=(cfg, child), daemon=True)
            proc.start()
            child.close()
            self.procs.append(proc)
            self.conns.append(parent)

    def results(self, seeds: list[int], deadline_s):
        """``(seed, score, records)`` in seed order (so datasets do not depend on timing);
        ``deadline_s(seed)`` is the longest time one episode may take from when its worker got it."""
        from multiprocessing.connection import wait

        todo, done = list(seeds), {}
        holding: dict[int, tuple[int, float]] = {}  # worker -> (seed, when it was sent)
        for seed in seeds:
            for w in range(len(self.conns)):
                if w not in holding and todo:
                    holding[w] = (todo[0], time.monotonic())
                    self.conns[w].send(todo.pop(0))
            while seed not in done:
                w, since = next((w, t) for w, (s, t) in holding.items() if s == seed)
                left = since + deadline_s(seed) - time.monotonic()
                ready = wait([self.conns[v] for v in holding], timeout=max(left, 0.0))
                if not ready and left <= 0:
                    raise self._stalled(w, seed, deadline_s(seed))
                for conn in ready:
                    v = self.conns.index(conn)
                    try:
                        kind, value = conn.recv()
                    except EOFError:
                        proc = self.procs[v]
                        proc.join(timeout=5)
                        raise UserError(f"collection worker pid {proc.pid} ended without its episode "
                                        f"(exit code {proc.exitcode})",
                                        hint="a signal or the kernel's OOM killer? try fewer --workers") from None  # fmt: skip
                    if kind == "error":
                        raise value
                    done[value[0]] = value
                    del holding[v]
                    if todo:
                        holding[v] = (todo[0], time.monotonic())
                        conn.send(todo.pop(0))
            yield done.pop(seed)

    def _stalled(self, w: int, seed: int, deadline: float) -> StalledWorker:
        pid = self.procs[w].pid
        return StalledWorker(
            f"episode seed {seed} did not arrive within {deadline:.0f} s: worker pid {pid} is {_process_state(pid)}",
            hint=f"if it was stopped, collect the rest with --seed {seed} (--episode-timeout sets the wait)",
        )

    def stop(self) -> None:
        """SIGKILL every worker (a stopped one ignores SIGTERM; its episode in flight is discarded
        anyway) and reap it, so none is left for the interpreter's exit to wait on."""
        for proc in self.procs:
            if proc.is_alive():
                proc.kill()
        for proc in self.procs:
            proc.join(timeout=10)
        for conn in self.conns:
            conn.close()


def _process_state(pid: int) -> str:
    """``stopped`` (SIGSTOP, a debugger), ``running``, ``sleeping``... from ``/proc/<pid>/stat``."""
    code = procfs.state(pid)
    if code is None:
        return "gone"
    names = dict(T="stopped", t="stopped", R="running", S="sleeping", D="waiting on I/O", Z="dead")  # /proc states
    return names.get(code, code)


def _worker_main(cfg: CollectConfig, conn) -> None:
    _worker_init(cfg)
    while True:
        try:
            seed = conn.recv()
        except EOFError:  # the parent is gone
            return
        try:
            conn.send(("ok", _worker_episode(seed)))
        except Exception as e:  # the parent raises it (a plain RuntimeError if it does not pickle)
            try:
                conn.send(("error", e))
            except Exception:
                conn.send(("error", RuntimeError(f"collection worker, seed {seed}: {type(e).__name__}: {e}")))


def _worker_init(cfg: CollectConfig) -> None:
    import signal

    from panoptes.processes import die_with_parent
    from panoptes.sim.tasks import get_task

    die_with_parent()  # a killed parent takes its workers with it, mid-episode or not
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    global _WORKER_ENV, _WORKER_NOISE
    _WORKER_NOISE = (cfg.action_noise, cfg.noise_tau_s)
    _WORKER_ENV = SimRobot(
        get_task(cfg.task, **cfg.task_overrides), SimConfig(width=cfg.width, height=cfg.height), get_robot(cfg.robot)
    )


def _worker_episode(seed: int) -> tuple[int, float, list[StepRecord]]:
    records: list[StepRecord] = []
    score, _ = run_expert_episode(_WORKER_ENV, seed, records.append, "pending", *_WORKER_NOISE)
    return seed, score, records


def _with_episode_id(r: StepRecord, episode_id: str) -> StepRecord:
    return StepRecord(episode_id=episode_id, index=r.index, timestamp=r.timestamp, frames=r.frames, joints=r.joints,
                      action=r.action)  # fmt: skip


def _progress(cfg: CollectConfig):
    if not cfg.progress:
        return None
    from tqdm import tqdm

    return tqdm(total=cfg.episodes, desc=f"collect {cfg.task}", unit="episode")  # not a key: a progress unit
