"""Leader-follower recording: the follower tracks the leader at ``control_hz`` (30 Hz); while an
episode is recording, every ``obs_every``-th tick (10 Hz) records the cameras (each frame with its
capture timestamp and valid flag), the follower's joints and the leader's joints (the action).

Episodes go through panoptes' ``ShardWriter``, one at a time, each written atomically: JPEG
encoding runs on a writer thread so the control loop keeps its rate. A servo fault or Ctrl-C stops
the recording and leaves the episode *pending*: the caller saves it whole or discards it
(``resolve_pending``). Earlier episodes are never touched.

Keyboard input is not read here: the CLI (or a test) puts ``TeleopEvent``s on the session's queue.
"""

from __future__ import annotations

import logging
import queue
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np

from panoptes.data.schema import StepRecord
from panoptes.data.writer import ShardWriter
from panoptes.interfaces import Clock, FrameSource
from panoptes_hw.config import TeleopConfig
from panoptes_hw.dynamixel.arm import DynamixelArm
from panoptes_hw.dynamixel.bus import COMM_TX_FAIL
from panoptes_hw.dynamixel.errors import (
    CalibrationError,
    CommunicationError,
    DynamixelError,
    ServoFault,
    ServoFaultError,
)
from panoptes_hw.episodes import EpisodeStream

logger = logging.getLogger(__name__)


class TeleopEvent(StrEnum):
    START = "start"  # start recording an episode
    STOP = "stop"  # stop and save it (or save a pending one)
    DISCARD = "discard"  # stop and throw it away (or a pending one)
    RECOVER = "recover"  # reboot faulted servos and resume tracking
    QUIT = "quit"


class SessionState(StrEnum):
    IDLE = "idle"  # tracking, not recording
    RECORDING = "recording"
    PENDING = "pending"  # an episode stopped by a fault or an interrupt: save or discard it
    FAULTED = "faulted"  # a follower servo reports a hardware error, or a servo went silent; tracking stopped


@dataclass(frozen=True, kw_only=True, slots=True)
class CameraLine:
    camera: str
    valid: bool
    age_s: float


@dataclass(frozen=True, kw_only=True, slots=True)
class TeleopStatus:
    """What the live display shows."""

    state: SessionState
    loop_hz: float
    overruns: int
    episode_id: str | None
    episode_steps: int
    episodes_saved: int
    episodes_discarded: int
    cameras: tuple[CameraLine, ...]
    faults: tuple[str, ...]
    hot_servos: tuple[int, ...]
    message: str


@dataclass(kw_only=True)
class TeleopSummary:
    saved: list[str] = field(default_factory=list)
    discarded: list[str] = field(default_factory=list)
    faults: list[str] = field(default_factory=list)
    ticks: int = 0


class TeleopSession:
    def __init__(
        self,
        *,
        leader: DynamixelArm,
        follower: DynamixelArm,
        cameras: FrameSource,
        writer: ShardWriter,
        config: TeleopConfig,
        clock: Clock,
        events: queue.Queue | None = None,
        on_status: Callable[[TeleopStatus], None] | None = None,
    ) -> None:
        if list(cameras.camera_names) != list(writer.cameras):
            raise ValueError(f"camera order {list(cameras.camera_names)} differs from the writer's {writer.cameras}")
        self.leader, self.follower, self.cameras, self.writer = leader, follower, cameras, writer
        self.config = config
        self.clock = clock
        self.events: queue.Queue = events if events is not None else queue.Queue()
        self.on_status = on_status
        self.state = SessionState.IDLE
        self.summary = TeleopSummary()
        self.episodes = EpisodeStream(writer, config.max_pending_steps)
        self._episode_t0 = 0.0
        self._faults: tuple[ServoFault, ...] = ()
        self._message = ""
        self._tick_times: deque[float] = deque(maxlen=90)
        self._overruns = 0
        self._last_frames: list = []
        self._hot: tuple[int, ...] = ()
        self._leader_faults: tuple[ServoFault, ...] = ()
        self._silent: dict[str, tuple[int, ...]] = {}  # arm name -> servos that stopped answering

    # ---- episode bookkeeping (the writer thread does the encoding) ------------------------------
    @property
    def episode_steps(self) -> int:
        return self.episodes.steps if self.episodes.open else 0

    @property
    def episode_id(self) -> str | None:
        return self.episodes.episode_id if self.episodes.open else None

    def _start_episode(self) -> None:
        episode_id = self.episodes.start()
        self._episode_t0 = self.clock.now()
        self.state = SessionState.RECORDING
        for arm in (self.leader, self.follower):
            arm.new_episode()  # supply-voltage warnings come once per episode
        self._message = f"recording {episode_id}"
        logger.info("recording episode %s", episode_id)

    def _finish(self, save: bool) -> str | None:
        episode_id = self.episodes.episode_id if self.episodes.open else None
        if episode_id is None:
            return None
        steps = self.episodes.steps
        info: dict[str, Any] = {"source": "teleop", "faults": [f.describe() for f in self._faults]}
        entry = self.episodes.finish(save, info)
        if entry is not None:
            self.summary.saved.append(episode_id)
            self._message = f"saved {episode_id} ({entry.length} steps)"
        else:
            self.summary.discarded.append(episode_id)
            self._message = f"discarded {episode_id} ({steps} steps)"
        return episode_id

    @property
    def pending(self) -> bool:
        """An episode stopped by a fault or an interrupt, waiting for ``resolve_pending``."""
        return self.episodes.open and self.state in (SessionState.PENDING, SessionState.FAULTED)

    def resolve_pending(self, save: bool) -> str | None:
        """Save the pending episode whole, or discard it. Needs no hardware."""
        episode_id = self._finish(save)
        if self.state is SessionState.PENDING:
            self.state = SessionState.IDLE
        return episode_id

    def close(self) -> None:
        """Discard an unresolved episode (never half-write it) and stop the writer thread."""
        if self.episodes.open:
            self._finish(save=False)
        self.episodes.close()

    # ---- the loop -----------------------------------------------------------------------------
    def prepare(self) -> None:
        """Follower torque on where it stands, then a slow approach to wherever the leader is."""
        for arm in (self.leader, self.follower):
            if arm.calibration is None:
                raise CalibrationError(
                    f"arm {arm.config.name!r} has no calibration; run `panoptes teleop calibrate --arm "
                    f"{arm.config.name}` and set its calibration: path in the config"
                )
        self.follower.enable_torque()
        self.follower.approach(lambda: self.leader.read_joints().position, self.clock)

    def run(self, max_ticks: int | None = None) -> TeleopSummary:
        """Track and record until QUIT (or ``max_ticks``). Ctrl-C and errors propagate; the episode
        being recorded is then left pending for ``resolve_pending``."""
        period = 1.0 / self.config.control_hz
        obs_every = self.config.obs_every
        tick = 0
        t_next = self.clock.now()
        try:
            while max_ticks is None or tick < max_ticks:
                if not self._handle_events():
                    break
                if self.state is not SessionState.FAULTED:
                    self._guarded(self._control_tick, tick % obs_every == 0)
                elif self._silent and tick % 3 == 0:
                    self._guarded(self._probe_silent)
                if tick % 3 == 0:
                    self._publish_status()
                tick += 1
                self.summary.ticks = tick
                now = self.clock.now()
                self._tick_times.append(now)
                t_next += period
                if now > t_next + period:  # more than a tick late: do not try to catch up
                    self._overruns += 1
                    t_next = now
                self.clock.sleep_until(t_next)
        finally:
            if self.state is SessionState.RECORDING:
                self.state = SessionState.PENDING
            self._publish_status()
        return self.summary

    def _handle_events(self) -> bool:
        while True:
            try:
                event = TeleopEvent(self.events.get_nowait())
            except queue.Empty:
                return True
            if event is TeleopEvent.QUIT:
                return False
            if event is TeleopEvent.START and self.state is SessionState.IDLE:
                self._start_episode()
            elif event in (TeleopEvent.STOP, TeleopEvent.DISCARD) and self.episodes.open:
                self._finish(save=event is TeleopEvent.STOP)
                if self.state in (SessionState.RECORDING, SessionState.PENDING):
                    self.state = SessionState.IDLE
            elif event is TeleopEvent.RECOVER and self.state is SessionState.FAULTED:
                self._guarded(self._recover)
            else:
                self._message = f"{event.value} does nothing while {self.state.value}"
            self._publish_status()

    def _control_tick(self, record: bool) -> None:
        leader = self.leader.read_state()
        follower = self.follower.read_state()
        self._hot = follower.hot
        if leader.faults != self._leader_faults:  # the leader is passive: report, keep going
            self._leader_faults = leader.faults
            for f in leader.faults:
                logger.warning("leader %s", f.describe())
        if follower.faults:
            self._on_fault(follower.faults)
            return
        action = leader.joint_state().position
        self.follower.command_joints(action)
        if record and self.state is SessionState.RECORDING:
            frames = self.cameras.latest_frames()
            self._last_frames = frames
            self.episodes.add(
                StepRecord(
                    episode_id=self.episodes.episode_id or "",
                    index=self.episodes.steps,
                    timestamp=follower.timestamp,
                    frames=tuple(frames),
                    joints=follower.joint_state().position,
                    action=np.asarray(action, dtype=np.float64),
                )
            )
            if self.clock.now() - self._episode_t0 > self.config.max_episode_s:
                self._finish(save=True)
                self.state = SessionState.IDLE
        elif record:
            self._last_frames = self.cameras.latest_frames()

    def _guarded(self, step: Callable, *args) -> None:
        """Run one step of the loop; a servo that stops answering or a recovery that fails leaves the
        session FAULTED (nothing is commanded) instead of ending it. A vanished adapter ends it."""
        try:
            step(*args)
        except CommunicationError as e:
            if e.result == COMM_TX_FAIL and "serial port is gone" in str(e):
                raise
            self._on_silent(e)
        except DynamixelError as e:  # a reboot that did not clear the fault, a setting that did not stick
            if isinstance(e, ServoFaultError):
                self._faults = e.faults
            self.state = SessionState.FAULTED
            self.summary.faults.append(str(e))
            logger.error("%s", e)
            self._message = f"still faulted: {e}. Press r to try again"
        except TimeoutError as e:  # the slow approach after a recovery did not arrive
            self.state = SessionState.FAULTED
            self._message = f"still faulted: {e}. Press r to try again"

    def _on_silent(self, error: CommunicationError) -> None:
        arm = next(
            (a for a in (self.follower, self.leader) if f"on {a.config.port} failed" in str(error)), self.follower
        )
        ids = tuple(error.servo_ids)
        if self._silent.get(arm.config.name) != ids:
            text = f"{arm.config.name} servos {list(ids)} do not answer: {error}"
            self.summary.faults.append(text)
            logger.error(text)
        self._silent[arm.config.name] = ids
        self.state = SessionState.FAULTED
        self._message = (
            f"{arm.config.name} servos {list(ids)} do not answer: tracking stopped; it resumes when they answer "
            "(check the cable)"
            + ("; the episode is pending: stop saves it, discard drops it" if self.episodes.open else "")
        )

    def _probe_silent(self) -> None:
        """While servos are silent: read both arms; once every servo answers, resume slowly."""
        follower = self.follower.read_state()
        self.leader.read_state()
        if follower.faults:
            self._silent = {}
            self._on_fault(follower.faults)
            return
        names = ", ".join(f"{k} servos {list(v)}" for k, v in self._silent.items())
        if self.episodes.open:
            self._message = f"{names} answer again; save or discard the pending episode to resume"
            return
        self._resume(f"{names} answer again; tracking again")

    def _resume(self, message: str) -> None:
        # Every servo holds where it is now, torque on, verified (a recovery cut short may have
        # left a rebooted servo limp while the arm still counts its torque as on).
        self.follower.enable_torque()
        # From where the follower is now, slowly, toward where the leader is now.
        self.follower.approach(lambda: self.leader.read_joints().position, self.clock)
        self._faults = ()
        self._silent = {}
        self.state = SessionState.IDLE
        self._message = message

    def _on_fault(self, faults: tuple[ServoFault, ...]) -> None:
        self._faults = faults
        text = [f"{f.describe()}: {f.advice()}" for f in faults]
        self.summary.faults.extend(text)
        for t in text:
            logger.error(t)
        self.state = SessionState.FAULTED
        self._message = "follower fault: tracking stopped" + (
            "; the episode is pending: stop saves it, discard drops it" if self.episodes.open else ""
        )

    def _recover(self) -> None:
        if self.episodes.open:
            self._message = "save or discard the pending episode before recovering"
            return
        if self._silent and not self._faults:
            self._probe_silent()  # nothing to reboot: resume if they answer again
            return
        ids = tuple(f.servo_id for f in self._faults)
        self.follower.reboot_and_resume(self.clock, ids)
        self._resume(f"rebooted servos {list(ids)}; tracking again")

    def _publish_status(self) -> None:
        if self.on_status is None:
            return
        times = self._tick_times
        hz = (len(times) - 1) / (times[-1] - times[0]) if len(times) > 2 and times[-1] > times[0] else 0.0
        now = time.monotonic()
        cams = tuple(
            CameraLine(camera=f.camera, valid=f.valid, age_s=now - f.timestamp if f.timestamp > 0 else float("inf"))
            for f in self._last_frames
        )
        self.on_status(
            TeleopStatus(
                state=self.state,
                loop_hz=hz,
                overruns=self._overruns,
                episode_id=self.episode_id,
                episode_steps=self.episode_steps,
                episodes_saved=len(self.summary.saved),
                episodes_discarded=len(self.summary.discarded),
                cameras=cams,
                faults=tuple(f.describe() for f in self._faults)
                + tuple(f"leader {f.describe()}" for f in self._leader_faults)
                + tuple(f"{arm} servos {list(ids)} do not answer" for arm, ids in self._silent.items()),
                hot_servos=self._hot,
                message=self._message,
            )
        )
