"""Chunked policy execution: the policy predicts T_p actions, the runner executes T_a of them.

The actions are spaced at the observation rate (10 Hz, as recorded) and executed at the control rate
(30 Hz) by linear interpolation. Written once for the simulator and the robot:
- a ``Clock`` says what time it is: ``WallClock`` on hardware; the simulator's clock steps physics;
- inference can run beside execution (``asynchronous=True``): the next chunk is requested before the
  current one ends and, when it arrives, execution joins it at the current time, skipping the actions
  whose time has passed (they were planned from an older observation);
- a policy with ``prefetch(obs)`` (the ``InferenceEngine``) is handed the observation step(s) the next
  chunk will need besides the newest one, at the observation tick(s) before that chunk is due (on the
  inference thread when asynchronous): the chunk call then encodes only the newest step;
- every target is clamped to the joint limits and to a maximum joint speed;
- ``estop`` is polled every control tick; when it returns True the runner holds the measured
  position, calls ``on_estop`` (the hardware layer turns torque off there) and stops;
- a policy that raises ``panoptes.errors.PolicyUnavailable`` (a policy server slow or gone) gets the
  same hold: the runner commands the measured position, notes why in ``RunStats.held``, and re-raises
  (torque goes off where the caller's context ends, as for any fault).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from panoptes import threads
from panoptes.errors import PolicyUnavailable
from panoptes.interfaces import Clock, JointSink
from panoptes.keys import CAMERA_VALID, IMAGES, JOINTS, PolicyObservation, RuntimeObservation
from panoptes.runtime.observer import ObservationAssembler


@runtime_checkable
class ChunkPolicy(Protocol):
    """What the runner needs of a policy (``WholeBodyPolicy`` is one; so are the reference rows)."""

    camera_names: Sequence[str]
    T_o: int
    T_p: int
    T_a: int

    def predict_action(self, obs: dict[str, Any]) -> Any:
        """obs: ``images`` (B, T_o, N, H, W, 3) uint8, ``camera_valid`` (B, T_o, N), ``joints`` (B, T_o, J)
        as torch tensors -> actions (B, T_p, J), model radians."""
        ...


class WallClock:
    """Real time (monotonic seconds)."""

    def now(self) -> float:
        return time.monotonic()

    def sleep_until(self, t: float) -> None:
        dt = t - time.monotonic()
        if dt > 0:
            time.sleep(dt)


@dataclass(frozen=True, kw_only=True)
class RunnerConfig:
    control_hz: float = 30.0
    action_hz: float = 10.0  # spacing of the predicted actions: the observation rate
    T_a: int | None = None  # executed actions per chunk; default the policy's
    max_velocity: float = 3.0  # rad/s per joint (the servo's no-load speed is about 8.5)
    asynchronous: bool = False

    def __post_init__(self) -> None:
        if self.control_hz <= 0 or self.action_hz <= 0 or self.max_velocity <= 0:
            raise ValueError(f"rates and max_velocity must be > 0, got {self}")
        if self.T_a is not None and self.T_a < 1:
            raise ValueError(f"T_a must be >= 1, got {self.T_a}")


@dataclass
class RunStats:
    ticks: int = 0
    chunks: int = 0
    inference_s: list[float] = field(default_factory=list)
    skipped_actions: int = 0  # actions whose time had passed when their chunk arrived
    skipped_ticks: int = 0  # control ticks missed because the loop ran late
    starved_ticks: int = 0  # ticks past the end of the current chunk with no new one yet
    velocity_limited: int = 0  # ticks where the speed limit clipped a target
    prefetches: int = 0  # observation steps handed to ``policy.prefetch`` ahead of their chunk
    prefetch_s: list[float] = field(default_factory=list)
    estopped: bool = False
    held: str | None = None  # why the runner held the follower and stopped (the policy gave no chunk)


def policy_input(obs: RuntimeObservation) -> PolicyObservation:
    import torch

    return {
        IMAGES: torch.from_numpy(np.ascontiguousarray(obs[IMAGES])),
        CAMERA_VALID: torch.from_numpy(np.ascontiguousarray(obs[CAMERA_VALID])),
        JOINTS: torch.from_numpy(np.ascontiguousarray(obs[JOINTS], dtype=np.float32)),
    }


def predict_chunk(policy: ChunkPolicy, obs: RuntimeObservation) -> np.ndarray:
    """(T_p, J) float64 actions for the first batch element."""
    import torch

    with torch.inference_mode():
        out = policy.predict_action(policy_input(obs))
    if isinstance(out, torch.Tensor):
        out = out.detach().float().cpu().numpy()
    out = np.asarray(out, dtype=np.float64)
    if out.ndim != 3 or out.shape[1] != policy.T_p:
        raise ValueError(f"predict_action must return (B, T_p={policy.T_p}, J), got shape {out.shape}")
    return out[0]


def chunk_due(t: float, start: float | None, T_a: int, dt_a: float, dt_c: float) -> bool:
    """Whether a synchronous runner asks for the next chunk at the control tick due at ``t``: there is
    none yet (``start`` None), or the current one, predicted from the observation sampled at ``start``
    (the clock's reading), has had its ``T_a`` actions' time, to the nearest control tick (period
    ``dt_c``). The clock's reading is a little after the tick it was taken at (a simulator's physics
    step, a real clock's jitter); an exact comparison would ask one whole tick late, every chunk."""
    return start is None or t >= start + T_a * dt_a - dt_c / 2


def limit_target(
    target: np.ndarray, last: np.ndarray, joint_limits: np.ndarray, max_velocity: float, dt: float
) -> tuple[np.ndarray, bool]:
    """One control tick's target as it may be sent: at most ``max_velocity * dt`` from the last target
    sent, then inside the joint limits (J, 2). -> (the target, whether the speed limit clipped it)."""
    step = max_velocity * dt
    clipped = np.clip(target, last - step, last + step)
    return np.clip(clipped, joint_limits[:, 0], joint_limits[:, 1]), not np.allclose(clipped, target)


@dataclass
class _Chunk:
    start: float  # time of the observation it was predicted from: action i is due at start + i / action_hz
    actions: np.ndarray  # (T_p, J)


class ChunkRunner:
    def __init__(
        self,
        policy: ChunkPolicy,
        assembler: ObservationAssembler,
        sink: JointSink,
        clock: Clock,
        joint_limits: np.ndarray,
        config: RunnerConfig | None = None,
        estop: Callable[[], bool] | None = None,
        on_estop: Callable[[], None] | None = None,
    ) -> None:
        self.policy = policy
        self.assembler = assembler
        self.sink = sink
        self.clock = clock
        self.limits = np.asarray(joint_limits, dtype=float)
        self.config = config or RunnerConfig()
        self.T_a = self.config.T_a or policy.T_a
        if not 1 <= self.T_a <= policy.T_p:
            raise ValueError(f"T_a={self.T_a} must be in [1, T_p={policy.T_p}]")
        self.estop = estop
        self.on_estop = on_estop
        self.stats = RunStats()
        self._pending: tuple[float, dict] | None = None
        self._result: _Chunk | None = None
        self._error: BaseException | None = None
        self._lock = threading.Lock()
        self._worker: threading.Thread | None = None
        self._end = float("inf")

    # ---- the loop ----------------------------------------------------------------------------------
    def run(self, duration_s: float, stop: Callable[[], bool] | None = None) -> RunStats:
        cfg = self.config
        dt_c, dt_a = 1.0 / cfg.control_hz, 1.0 / cfg.action_hz
        clock = self.clock
        t0 = clock.now()
        self._end = t0 + duration_s
        last = np.asarray(self.assembler.joints.read_joints().position, dtype=float)
        next_obs = t0
        chunk: _Chunk | None = None
        tick = 0
        while True:
            t = t0 + tick * dt_c
            if t >= t0 + duration_s - 1e-9:
                break
            clock.sleep_until(t)
            late = int((clock.now() - t) // dt_c)
            if late > 0:  # the loop fell behind: skip to the current tick
                self.stats.skipped_ticks += late
                tick += late
                continue
            if self.estop is not None and self.estop():
                self._emergency_stop()
                break
            if stop is not None and stop():
                break
            threads.govern()  # another process took a core or gave one back: follow it (cheap when not due)
            observed = t >= next_obs - 1e-9
            if observed:
                self.assembler.sample()
                next_obs += dt_a
                while next_obs <= t:
                    next_obs += dt_a
            try:
                chunk = self._next_chunk(chunk, t, dt_a)
                if observed:
                    self._maybe_prefetch(chunk, t, dt_a)
            except PolicyUnavailable as e:
                self._hold(e)
                raise
            now = clock.now()  # later than t when inference ran on this thread: act for the present
            target = self._target(chunk, max(t, now), dt_a)
            target = self._limit(target, last, dt_c)
            self.sink.command_joints(target)
            last = target
            self.stats.ticks += 1
            tick += 1
        self._join()
        return self.stats

    def _next_chunk(self, chunk: _Chunk | None, t: float, dt_a: float) -> _Chunk:
        ends = None if chunk is None else chunk.start + self.T_a * dt_a
        if not self.config.asynchronous:
            if chunk_due(t, None if chunk is None else chunk.start, self.T_a, dt_a, 1.0 / self.config.control_hz):
                chunk = self._infer_now()
            return chunk
        # Asynchronous: take a finished chunk; ask for the next one early enough to arrive in time.
        self._raise_worker_error()
        with self._lock:
            ready, self._result = self._result, None
        if ready is not None:
            if chunk is not None:
                self.stats.skipped_actions += max(0, int((t - ready.start) // dt_a))
            chunk = ready
            ends = chunk.start + self.T_a * dt_a
        if chunk is None:
            return self._infer_now()
        if t >= ends - self._lead(dt_a) and self._pending is None and not self._busy():
            self._request(self.assembler.history[-1].time, self.assembler.observation())
        return chunk

    def _lead(self, dt_a: float) -> float:
        """How long before a chunk ends the next one is asked for (asynchronous): recent inference + one step."""
        return (np.mean(self.stats.inference_s[-5:]) if self.stats.inference_s else 0.1) + dt_a

    def _busy(self) -> bool:
        return self._worker is not None and self._worker.is_alive()

    def _maybe_prefetch(self, chunk: _Chunk, t: float, dt_a: float) -> None:
        """Encode this observation step ahead if the next chunk will use it but is not asked for yet."""
        prefetch = getattr(self.policy, "prefetch", None)
        T_o = getattr(self.policy, "T_o", 1)
        if prefetch is None or T_o < 2:
            return
        due = chunk.start + self.T_a * dt_a  # when the next chunk is asked for (synchronous)
        if self.config.asynchronous:
            due -= self._lead(dt_a)
        half = 0.5 / self.config.control_hz  # the tick nearest a time, as chunk_due
        if not (due - (T_o - 1) * dt_a - half <= t < due - half) or due >= self._end - 1e-9:
            return
        newest = {k: v[:, -1:] for k, v in self.assembler.observation().items()}  # (1, 1, ...): this step only
        if not self.config.asynchronous:
            self._run_prefetch(prefetch, newest)
        elif self._pending is None and not self._busy():
            self._worker = threading.Thread(
                target=self._prefetch_worker, args=(prefetch, newest), name="panoptes-prefetch", daemon=True
            )
            self._worker.start()

    def _run_prefetch(self, prefetch: Callable[[dict], None], obs: dict) -> None:
        import torch

        start = time.perf_counter()
        with torch.inference_mode():
            prefetch(policy_input(obs))
        self.stats.prefetch_s.append(time.perf_counter() - start)
        self.stats.prefetches += 1

    def _prefetch_worker(self, prefetch: Callable[[dict], None], obs: dict) -> None:
        try:
            self._run_prefetch(prefetch, obs)
        except BaseException as e:  # re-raised on the control thread
            self._error = e

    def _infer_now(self) -> _Chunk:
        obs_time = self.assembler.history[-1].time
        start = time.perf_counter()
        actions = predict_chunk(self.policy, self.assembler.observation())
        self.stats.inference_s.append(time.perf_counter() - start)
        self.stats.chunks += 1
        return _Chunk(start=obs_time, actions=actions)

    def _target(self, chunk: _Chunk, t: float, dt_a: float) -> np.ndarray:
        u = (t - chunk.start) / dt_a
        last = len(chunk.actions) - 1
        if u >= self.T_a:
            self.stats.starved_ticks += 1
        u = min(max(u, 0.0), float(last))
        i = min(int(np.floor(u)), last)
        j = min(i + 1, last)
        frac = u - i
        return chunk.actions[i] * (1 - frac) + chunk.actions[j] * frac

    def _limit(self, target: np.ndarray, last: np.ndarray, dt: float) -> np.ndarray:
        limited, slowed = limit_target(target, last, self.limits, self.config.max_velocity, dt)
        self.stats.velocity_limited += slowed
        return limited

    def _emergency_stop(self) -> None:
        self.stats.estopped = True
        hold = np.asarray(self.assembler.joints.read_joints().position, dtype=float)
        self.sink.command_joints(np.clip(hold, self.limits[:, 0], self.limits[:, 1]))
        if self.on_estop is not None:
            self.on_estop()

    def _hold(self, why: BaseException) -> None:
        """The policy gave no chunk: stay where the follower is (not where the last chunk was going)."""
        self.stats.held = str(why)
        hold = np.asarray(self.assembler.joints.read_joints().position, dtype=float)
        self.sink.command_joints(np.clip(hold, self.limits[:, 0], self.limits[:, 1]))

    # ---- the inference worker ------------------------------------------------------------------
    def _request(self, obs_time: float, obs: dict) -> None:
        self._pending = (obs_time, obs)
        self._worker = threading.Thread(target=self._work, name="panoptes-inference", daemon=True)
        self._worker.start()

    def _work(self) -> None:
        obs_time, obs = self._pending
        try:
            start = time.perf_counter()
            actions = predict_chunk(self.policy, obs)
            self.stats.inference_s.append(time.perf_counter() - start)
            self.stats.chunks += 1
            with self._lock:
                self._result = _Chunk(start=obs_time, actions=actions)
        except BaseException as e:  # re-raised on the control thread
            self._error = e
        finally:
            self._pending = None

    def _raise_worker_error(self) -> None:
        if self._error is not None:
            err, self._error = self._error, None
            if isinstance(err, PolicyUnavailable):  # its own message names the source; the caller holds
                raise err
            raise RuntimeError(f"policy inference failed: {err}") from err

    def _join(self) -> None:
        if self._worker is not None:
            self._worker.join(timeout=30)
        try:
            self._raise_worker_error()
        except PolicyUnavailable as e:
            self._hold(e)
            raise


class HoldPolicy:
    """The do-nothing reference: every action is the latest observed joint position (lower bound)."""

    def __init__(self, camera_names: Sequence[str], T_o: int = 2, T_p: int = 16, T_a: int = 8) -> None:
        self.camera_names = list(camera_names)
        self.T_o, self.T_p, self.T_a = T_o, T_p, T_a

    def predict_action(self, obs: dict[str, Any]) -> np.ndarray:
        joints = np.asarray(obs[JOINTS])[:, -1]  # (B, J)
        return np.repeat(joints[:, None], self.T_p, axis=1)
