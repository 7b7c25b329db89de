"""Benchmarks (commands that print figures, not timed tests): 30 Hz loop jitter, sync-read round
trips against the emulated chain or a chain on ``--port`` (a real arm, any emulator), and the
camera pipeline (fake cameras -> shared memory -> reader).
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Sequence
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass

import numpy as np

from panoptes.robot.registry import get_robot
from panoptes_hw.cameras import CameraConfig, CameraRig, CameraRigConfig
from panoptes_hw.clock import MonotonicClock
from panoptes_hw.dynamixel.bus import BusConfig, DynamixelBus
from panoptes_hw.dynamixel.control_table import STATE_REGISTERS, Reg, get_control_table
from panoptes_hw.dynamixel.errors import CommunicationError, SetupError
from panoptes_hw.emulator import EmulatorConfig, ServoChain

TABLE = get_control_table("XC330-M288-T")
STATE_BLOCK = TABLE.block(STATE_REGISTERS)  # what the arm reads every cycle


@dataclass(frozen=True, kw_only=True)
class Percentiles:
    p50: float
    p99: float
    max: float

    @classmethod
    def of(cls, values) -> Percentiles:
        v = np.asarray(values, dtype=np.float64)
        if v.size == 0:
            return cls(p50=float("nan"), p99=float("nan"), max=float("nan"))
        return cls(p50=float(np.percentile(v, 50)), p99=float(np.percentile(v, 99)), max=float(v.max()))


@dataclass(frozen=True, kw_only=True)
class LoopBench:
    hz: float
    ticks: int
    period_error_ms: Percentiles  # |actual period - nominal|
    lateness_ms: Percentiles  # tick start after its scheduled time
    work_ms: Percentiles  # leader sync read + follower sync read + sync write per tick


@dataclass(frozen=True, kw_only=True)
class CameraBench:
    cameras: int
    shape: tuple[int, int, int]
    seconds: float
    reader_hz: float
    published_fps: float  # frames written to shared memory per second, all cameras
    delivered_fps: float  # new frames the reader got per second, all cameras
    per_camera_fps: Percentiles
    age_ms: Percentiles  # now - capture timestamp of the frames delivered
    read_ms: Percentiles  # one latest_frames() call (copies every camera)
    invalid_fraction: float


@contextmanager
def _chain(port: str | None, baudrate: int, ids: Sequence[int]) -> Iterator[DynamixelBus]:
    """A connected bus on ``port`` (a real chain, or any emulator), or on a fresh emulated chain of
    ``ids`` when ``port`` is None. Nothing here turns the torque on: goals written with the torque
    off move nothing, and cost the bus the same."""
    with ExitStack() as stack:
        emulated = port is None
        if port is None:
            port = stack.enter_context(ServoChain(EmulatorConfig(ids=tuple(ids)))).port
        bus = stack.enter_context(DynamixelBus(BusConfig(port=port, baudrate=baudrate), TABLE))
        missing = []
        for i in ids:
            try:
                bus.ping(i)
            except CommunicationError:
                missing.append(i)
        if missing:
            raise SetupError(
                f"servos {missing} do not answer on {port} at {baudrate} bit/s; check --ids, --baud and the power"
            )
        if emulated:  # as the arm sets it up (return_delay_time: 0); the factory 500 us per servo
            for i in ids:  # would starve the in-process emulator of the interpreter lock
                bus.write(i, TABLE[Reg.RETURN_DELAY_TIME], 0)
        yield bus


def _read(bus: DynamixelBus, ids: Sequence[int]) -> dict:
    return bus.sync_read(ids, *STATE_BLOCK)


def bench_sync_read(
    n: int = 500, *, port: str | None = None, baudrate: int = 4_000_000, ids: Sequence[int] = tuple(range(9))
) -> Percentiles:
    """Round trip of one sync read (the arm's state block of every servo) through dynamixel-sdk, in
    ms: against ``port``, or the emulator on a pty."""
    with _chain(port, baudrate, ids) as bus:
        for _ in range(20):
            _read(bus, ids)
        times = []
        for _ in range(n):
            t0 = time.perf_counter()
            _read(bus, ids)
            times.append((time.perf_counter() - t0) * 1e3)
    return Percentiles.of(times)


def bench_loop(
    seconds: float = 5.0,
    hz: float = 30.0,
    *,
    port: str | None = None,
    baudrate: int = 4_000_000,
    ids: Sequence[int] = tuple(range(9)),
) -> LoopBench:
    """The teleoperation tick: read the leader, read the follower, write the follower's goals (two
    sync reads and a sync write), paced by the monotonic clock. Against two emulated chains, or
    with ``port`` both reads and the write go to that one chain (goal := present position, torque
    left as it is: nothing moves)."""
    clock = MonotonicClock()
    period = 1.0 / hz
    goal = TABLE[Reg.GOAL_POSITION]
    with ExitStack() as stack:
        follower = stack.enter_context(_chain(port, baudrate, ids))
        leader = follower if port is not None else stack.enter_context(_chain(None, baudrate, ids))
        starts, work = [], []
        t_next = clock.now()
        end = t_next + seconds
        while t_next < end:
            clock.sleep_until(t_next)
            t0 = clock.now()
            starts.append((t0, t_next))
            _read(leader, ids)
            state = _read(follower, ids)
            follower.sync_write(
                goal, {i: TABLE.decode_from_block(Reg.PRESENT_POSITION, STATE_BLOCK[0], state[i].data) for i in ids}
            )
            work.append((clock.now() - t0) * 1e3)
            t_next += period
    actual = np.array([s for s, _ in starts])
    scheduled = np.array([t for _, t in starts])
    return LoopBench(
        hz=hz,
        ticks=len(starts),
        period_error_ms=Percentiles.of(np.abs(np.diff(actual) - period) * 1e3),
        lateness_ms=Percentiles.of((actual - scheduled) * 1e3),
        work_ms=Percentiles.of(work),
    )


def bench_cameras(
    n_cameras: int = 21,
    seconds: float = 5.0,
    width: int = 640,
    height: int = 480,
    fps: float = 30.0,
    reader_hz: float = 30.0,
) -> CameraBench:
    """``n_cameras`` fake cameras, each in its capture process, into shared memory; a reader at
    ``reader_hz`` (the control loop's rate) takes every camera's latest frame."""
    robot = get_robot("robopanoptes")
    names = [c.name for c in robot.body_cameras][:n_cameras]
    names += [f"extra{i}" for i in range(n_cameras - len(names))]
    cams = tuple(CameraConfig(name=n, source="fake", width=width, height=height, fps=fps) for n in names)
    with CameraRig(CameraRigConfig(devices=cams, ready_timeout_s=60.0)) as rig:
        time.sleep(0.5)
        start_frames = [s.frames for s in rig.stats()]
        last_seq = [-1] * len(cams)
        new = np.zeros(len(cams), dtype=np.int64)
        ages, reads, invalid, total = [], [], 0, 0
        clock = MonotonicClock()
        t0 = t_next = clock.now()
        while clock.now() - t0 < seconds:
            clock.sleep_until(t_next)
            r0 = time.perf_counter()
            frames = rig.latest_frames()
            now = time.monotonic()
            reads.append((time.perf_counter() - r0) * 1e3)
            for k, f in enumerate(frames):
                total += 1
                invalid += int(not f.valid)
                if f.seq != last_seq[k] and f.seq >= 0:
                    new[k] += 1
                    last_seq[k] = f.seq
                    ages.append((now - f.timestamp) * 1e3)
            t_next += 1.0 / reader_hz
        elapsed = clock.now() - t0
        published = sum(s.frames for s in rig.stats()) - sum(start_frames)
    return CameraBench(
        cameras=len(cams),
        shape=cams[0].output_shape,
        seconds=elapsed,
        reader_hz=reader_hz,
        published_fps=published / elapsed,
        delivered_fps=float(new.sum()) / elapsed,
        per_camera_fps=Percentiles.of(new / elapsed),
        age_ms=Percentiles.of(ages),
        read_ms=Percentiles.of(reads),
        invalid_fraction=invalid / max(total, 1),
    )


def format_report(
    loop: LoopBench | None, rtt: Percentiles | None, cams: CameraBench | None, *, target: str = ""
) -> str:
    out = []
    if loop is not None:
        out.append(
            f"control loop {loop.hz:.0f} Hz{f' ({target})' if target else ''}, {loop.ticks} ticks: period error p50 {loop.period_error_ms.p50:.2f} ms, "
            f"p99 {loop.period_error_ms.p99:.2f} ms (max {loop.period_error_ms.max:.2f}); start lateness p50 "
            f"{loop.lateness_ms.p50:.2f} ms, p99 {loop.lateness_ms.p99:.2f} ms; leader read + follower read + write p50 "
            f"{loop.work_ms.p50:.2f} ms, p99 {loop.work_ms.p99:.2f} ms"
        )
    if rtt is not None:
        out.append(
            f"sync read ({target or '9 servos x 77 bytes, emulator on a pty'}): p50 {rtt.p50:.3f} ms, p99 {rtt.p99:.3f} ms, "
            f"max {rtt.max:.2f} ms"
        )
    if cams is not None:
        h, w, _ = cams.shape
        out.append(
            f"cameras: {cams.cameras} fake x {w}x{h} -> shared memory -> reader at {cams.reader_hz:.0f} Hz for "
            f"{cams.seconds:.1f} s: published {cams.published_fps:.0f} frames/s, delivered {cams.delivered_fps:.0f} "
            f"new frames/s (per camera p50 {cams.per_camera_fps.p50:.1f}/s); age of delivered frames p50 "
            f"{cams.age_ms.p50:.1f} ms, p99 {cams.age_ms.p99:.1f} ms; one read of all cameras p50 "
            f"{cams.read_ms.p50:.1f} ms, p99 {cams.read_ms.p99:.1f} ms; invalid {100 * cams.invalid_fraction:.1f} %"
        )
    return "\n".join(out)
