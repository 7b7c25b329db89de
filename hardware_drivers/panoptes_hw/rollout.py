"""Policy rollout on the real robot, through the same runtime as the simulator.

panoptes' ``ObservationAssembler`` builds the observations (the last T_o at 10 Hz, camera-failure
masks from the frames' valid flags and ages) and its ``ChunkRunner`` executes T_a of T_p actions
at 30 Hz with inference beside execution, skipping actions whose time has passed, and clamping to
the joint and velocity limits. Camera poses come from forward kinematics inside the policy, from
the joint angles in the observation. This module only supplies the robot, the start pose, the
emergency stop and, optionally, a recording of the rollout in the same shard format.
"""

from __future__ import annotations

import logging
import queue
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

import numpy as np

from panoptes.data.schema import StepRecord
from panoptes.interfaces import Clock, Frame, FrameSource, JointSink, JointSource, JointState
from panoptes_hw.config import RolloutConfig
from panoptes_hw.episodes import EpisodeStream
from panoptes_hw.robot import PanoptesRobot

logger = logging.getLogger(__name__)


class RolloutEvent(StrEnum):
    ESTOP = "estop"  # hold where it is, torque off, stop
    STOP = "stop"  # end the rollout normally


@dataclass(kw_only=True)
class RolloutResult:
    ticks: int
    chunks: int
    skipped_actions: int
    velocity_limited: int
    estopped: bool
    episode_id: str | None  # the recorded rollout, when recording
    inference_s: list[float]


class RecordingTap:
    """Sits between the robot and the assembler. Each observation sample (frames, then joints)
    becomes a StepRecord whose action is the last joint target sent to the robot."""

    def __init__(self, robot: FrameSource, joints: JointSource, sink: JointSink, stream: EpisodeStream | None) -> None:
        self._frames, self._joints, self._sink = robot, joints, sink
        self.stream = stream
        self._pending: list[Frame] | None = None
        self.last_target: np.ndarray | None = None

    @property
    def camera_names(self) -> Sequence[str]:
        return self._frames.camera_names

    def latest_frames(self) -> list[Frame]:
        frames = self._frames.latest_frames()
        self._pending = frames
        return frames

    def read_joints(self) -> JointState:
        state = self._joints.read_joints()
        if self.stream is not None and self.stream.open and self._pending is not None:
            action = self.last_target if self.last_target is not None else state.position
            self.stream.add(
                StepRecord(
                    episode_id=self.stream.episode_id or "",
                    index=self.stream.steps,
                    timestamp=state.timestamp,
                    frames=tuple(self._pending),
                    joints=np.asarray(state.position, dtype=np.float64),
                    action=np.asarray(action, dtype=np.float64),
                )
            )
        self._pending = None
        return state

    def command_joints(self, target: np.ndarray) -> None:
        self._sink.command_joints(target)
        self.last_target = np.asarray(target, dtype=np.float64)


def run_rollout(
    *,
    policy: Any,
    robot: PanoptesRobot,
    config: RolloutConfig,
    clock: Clock,
    events: queue.Queue | None = None,
    blink_mode: str = "mask",
    stream: EpisodeStream | None = None,
    max_frame_age_s: float | None = None,
) -> RolloutResult:
    """Move slowly to the start pose, then run the policy until ``max_duration_s``, STOP or ESTOP.

    ``stream`` records the rollout (its episode stays open for the caller to save or discard, so an
    interrupted rollout is kept or dropped whole). ``policy`` has ``predict_action(obs) -> (B, T_p,
    J)``, ``camera_names``, ``T_o``, ``T_p``, ``T_a``.
    """
    from panoptes.runtime.observer import ObservationAssembler
    from panoptes.runtime.runner import ChunkRunner, RunnerConfig

    events = events if events is not None else queue.Queue()
    latched: dict[str, bool] = {"estop": False, "stop": False}

    def poll(kind: RolloutEvent) -> bool:
        while True:
            try:
                e = RolloutEvent(events.get_nowait())
            except queue.Empty:
                break
            latched["estop" if e is RolloutEvent.ESTOP else "stop"] = True
        return latched[kind.value]

    def on_estop() -> None:
        logger.warning("emergency stop: follower torque off")
        robot.follower.disable_torque()

    robot.move_to_start(clock)
    if poll(RolloutEvent.ESTOP):
        on_estop()
        return RolloutResult(
            ticks=0, chunks=0, skipped_actions=0, velocity_limited=0, estopped=True, episode_id=None, inference_s=[]
        )
    tap = RecordingTap(robot, robot, robot, stream)
    if stream is not None and not stream.open:
        stream.start()
    age = max_frame_age_s if max_frame_age_s is not None else getattr(robot.config.cameras, "max_age_s", 1.0)
    assembler = ObservationAssembler(
        frames=tap, joints=tap, cameras=list(policy.camera_names), T_o=policy.T_o, clock=clock,
        blink_mode=blink_mode, max_frame_age_s=age,
    )  # fmt: skip
    runner = ChunkRunner(
        policy,
        assembler,
        tap,
        clock,
        joint_limits=robot.description.joint_limits,
        config=RunnerConfig(
            control_hz=config.control_hz, action_hz=config.obs_hz, max_velocity=config.max_velocity, asynchronous=True
        ),
        estop=lambda: poll(RolloutEvent.ESTOP),
        on_estop=on_estop,
    )
    stats = runner.run(config.max_duration_s, stop=lambda: poll(RolloutEvent.STOP))
    return RolloutResult(
        ticks=stats.ticks,
        chunks=stats.chunks,
        skipped_actions=stats.skipped_actions,
        velocity_limited=stats.velocity_limited,
        estopped=stats.estopped,
        episode_id=stream.episode_id if stream is not None else None,
        inference_s=list(stats.inference_s),
    )
