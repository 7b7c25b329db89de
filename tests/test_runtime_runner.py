"""The chunk runner: T_a of T_p actions at the control rate, interpolation, limits, skipping, e-stop."""

import time

import numpy as np
import pytest

from panoptes.interfaces import Frame, JointState
from panoptes.runtime.observer import ObservationAssembler
from panoptes.runtime.runner import ChunkRunner, HoldPolicy, RunnerConfig, WallClock

LIMITS = np.array([[-1.5, 1.5], [-1.5, 1.5]])


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t

    def sleep_until(self, t: float) -> None:
        self.t = max(self.t, t)


class FakeRobot:
    """Tracks its targets perfectly; records every command with the time it was sent."""

    def __init__(self, clock) -> None:
        self.clock = clock
        self.camera_names = ["cam"]
        self.q = np.zeros(2)
        self.commands: list[tuple[float, np.ndarray]] = []

    def latest_frames(self):
        t = self.clock.now()
        return [Frame(camera="cam", timestamp=t, image=np.zeros((4, 4, 3), np.uint8), seq=int(t * 1000))]

    def read_joints(self):
        return JointState(timestamp=self.clock.now(), position=self.q.copy())

    def command_joints(self, target):
        self.commands.append((self.clock.now(), np.asarray(target).copy()))
        self.q = np.asarray(target).copy()


class RampPolicy:
    """Action i of a chunk predicted at observation time t is (t + i * 0.1) * rate on joint 0:
    a policy whose plan is a known function of time, so we can check what was executed when."""

    camera_names = ["cam"]
    T_o, T_p, T_a = 2, 16, 8

    def __init__(self, clock, rate=0.5, delay=0.0) -> None:
        self.clock, self.rate, self.delay, self.calls = clock, rate, delay, []

    def predict_action(self, obs):
        t = self.clock.now()
        self.calls.append(t)
        if self.delay:
            if isinstance(self.clock, FakeClock):
                self.clock.t += self.delay  # inference takes time on this clock
            else:
                time.sleep(self.delay)
        a = np.zeros((1, self.T_p, 2))
        a[0, :, 0] = (t + np.arange(self.T_p) * 0.1) * self.rate
        return a


def setup(policy_cls=RampPolicy, clock=None, **kw):
    clock = clock or FakeClock()
    robot = FakeRobot(clock)
    policy = policy_cls(clock, **kw)
    obs = ObservationAssembler(robot, robot, ["cam"], 2, clock)
    return clock, robot, policy, obs


def test_executes_T_a_actions_per_chunk_interpolated_at_30_hz():
    clock, robot, policy, obs = setup()
    runner = ChunkRunner(policy, obs, robot, clock, LIMITS, RunnerConfig())
    stats = runner.run(2.4)
    assert stats.ticks == 72 and len(robot.commands) == 72
    assert stats.chunks == 3  # 2.4 s / (8 actions at 10 Hz)
    np.testing.assert_allclose(policy.calls, [0.0, 0.8, 1.6], atol=1e-9)
    times = np.array([t for t, _ in robot.commands])
    targets = np.array([c[0] for _, c in robot.commands])
    np.testing.assert_allclose(targets, times * 0.5, atol=1e-9)  # linear between the 10 Hz actions


def test_velocity_and_joint_limits_clamp_targets():
    clock, robot, policy, obs = setup(rate=20.0)  # 20 rad/s asked for; limit 3 rad/s
    runner = ChunkRunner(policy, obs, robot, clock, LIMITS, RunnerConfig(max_velocity=3.0))
    runner.run(1.0)
    q = np.array([c[0] for _, c in robot.commands])
    assert np.all(np.abs(np.diff(q)) <= 3.0 / 30 + 1e-9)
    assert q.max() == pytest.approx(1.5)  # the joint limit
    assert runner.stats.velocity_limited > 0


def test_actions_whose_time_passed_during_inference_are_skipped():
    clock, robot, policy, obs = setup(delay=0.25)
    runner = ChunkRunner(policy, obs, robot, clock, LIMITS, RunnerConfig(max_velocity=100))
    runner.run(1.6)
    first_t, first_q = robot.commands[0]
    assert first_t == pytest.approx(0.25, abs=1e-6)  # the first command went out after inference
    # ... and it is the action planned for 0.25 s, not the stale one planned for 0.0 s
    assert first_q[0] == pytest.approx(0.25 * 0.5, abs=1e-6)
    assert runner.stats.skipped_ticks >= 7


def test_emergency_stop_holds_position_and_calls_the_hook():
    clock, robot, policy, obs = setup()
    called = []
    runner = ChunkRunner(
        policy,
        obs,
        robot,
        clock,
        LIMITS,
        RunnerConfig(),
        estop=lambda: clock.now() > 0.5,
        on_estop=lambda: called.append(1),
    )
    stats = runner.run(5.0)
    assert stats.estopped and called == [1]
    assert robot.commands[-1][0] == pytest.approx(robot.commands[-2][0] + 1 / 30, abs=1e-6)
    np.testing.assert_allclose(robot.commands[-1][1], robot.commands[-2][1])  # held where it was
    assert clock.now() < 0.6


def test_asynchronous_inference_runs_beside_execution_on_wall_time():
    clock, robot, policy, obs = setup(clock=WallClock(), delay=0.05)
    runner = ChunkRunner(policy, obs, robot, clock, LIMITS, RunnerConfig(asynchronous=True, max_velocity=100))
    start = clock.now()
    stats = runner.run(1.0)
    assert stats.chunks >= 2
    assert stats.starved_ticks == 0  # the next chunk was requested early enough
    gaps = np.diff([t for t, _ in robot.commands])
    assert gaps.max() < 0.05  # execution never waited for inference
    assert clock.now() - start < 1.5


def test_hold_policy_repeats_the_last_joints():
    p = HoldPolicy(["cam"], T_p=4)
    out = p.predict_action({"joints": np.array([[[0.0, 1.0], [0.5, -0.5]]])})
    assert out.shape == (1, 4, 2) and np.all(out[0] == [0.5, -0.5])
