"""Benchmarks (commands that print figures, not timed tests): 30 Hz loop jitter, sync-read round
trips against the emulated chain, and the camera pipeline (fake cameras -> shared memory -> reader).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from panoptes.robot.registry import get_robot
from panoptes_hw.cameras import CameraConfig, CameraRig, CameraRigConfig
from panoptes_hw.clock import MonotonicClock
from panoptes_hw.dynamixel.arm import ArmConfig, DynamixelArm
from panoptes_hw.dynamixel.calibration import identity_calibration
from panoptes_hw.emulator import ServoChain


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


def _emulated_arm(chain: ServoChain) -> DynamixelArm:
    robot = get_robot("robopanoptes")
    cfg = ArmConfig(port=chain.port)
    cal = identity_calibration(
        arm="bench", model=cfg.model, ticks_per_turn=4096, servo_ids=cfg.ids, joint_names=robot.joint_names
    )
    return DynamixelArm(cfg, robot, cal)


def bench_sync_read(n: int = 500) -> Percentiles:
    """Round trip of one 9-servo sync read (77 bytes each) through dynamixel-sdk and the pty, in ms."""
    with ServoChain() as chain, _emulated_arm(chain) as arm:
        for _ in range(20):
            arm.read_state()
        times = []
        for _ in range(n):
            t0 = time.perf_counter()
            arm.read_state()
            times.append((time.perf_counter() - t0) * 1e3)
    return Percentiles.of(times)


def bench_loop(seconds: float = 5.0, hz: float = 30.0) -> LoopBench:
    """The teleoperation tick against two emulated chains: read the leader, read the follower,
    write the follower's goals (two sync reads and a sync write), paced by the monotonic clock."""
    clock = MonotonicClock()
    period = 1.0 / hz
    with ServoChain() as lc, ServoChain() as fc, _emulated_arm(lc) as leader, _emulated_arm(fc) as follower:
        lc.hand_motion = lambda t: [2048 + 200 * np.sin(t + k) for k in range(9)]
        follower.enable_torque()
        starts, work = [], []
        t_next = clock.now()
        end = t_next + seconds
        while t_next < end:
            clock.sleep_until(t_next)
            t0 = clock.now()
            starts.append((t0, t_next))
            target = leader.read_state().position
            follower.read_state()
            follower.command_joints(target)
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


def format_report(loop: LoopBench | None, rtt: Percentiles | None, cams: CameraBench | None) -> str:
    out = []
    if loop is not None:
        out.append(
            f"control loop {loop.hz:.0f} Hz, {loop.ticks} ticks: period error p50 {loop.period_error_ms.p50:.2f} ms, "
            f"p99 {loop.period_error_ms.p99:.2f} ms (max {loop.period_error_ms.max:.2f}); start lateness p50 "
            f"{loop.lateness_ms.p50:.2f} ms, p99 {loop.lateness_ms.p99:.2f} ms; leader read + follower read + write p50 "
            f"{loop.work_ms.p50:.2f} ms, p99 {loop.work_ms.p99:.2f} ms"
        )
    if rtt is not None:
        out.append(
            f"sync read (9 servos x 77 bytes, emulator on a pty): p50 {rtt.p50:.3f} ms, p99 {rtt.p99:.3f} ms, "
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
