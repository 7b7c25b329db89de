"""The simulated robot behind the runtime interfaces (FrameSource, JointSource, JointSink).

A rollout cannot tell it from the real robot: it reads timestamped frames and joint states and sends
joint targets. Time is simulated: ``SimClock.sleep_until`` steps the physics, so a rollout runs as
fast as the CPU allows. Control runs at 30 Hz and observations at 10 Hz, as on the robot.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from panoptes.errors import ConfigError
from panoptes.interfaces import Frame, JointState
from panoptes.robot.description import RobotDescription
from panoptes.robot.registry import get_robot
from panoptes.sim.backend import import_mujoco
from panoptes.sim.mjcf import ActuatorParams, RobotAppearance
from panoptes.sim.scene import SceneBuilder, SceneOptions
from panoptes.sim.tasks.base import SimTask, TaskScore


@dataclass(frozen=True, kw_only=True)
class SimConfig:
    width: int = 96
    height: int = 96
    control_hz: float = 30.0
    obs_hz: float = 10.0
    cameras: tuple[str, ...] | None = None  # rendered cameras; default every camera of the robot
    scene: SceneOptions = field(default_factory=SceneOptions)
    actuators: ActuatorParams = field(default_factory=ActuatorParams)
    appearance: RobotAppearance = field(default_factory=RobotAppearance)

    def __post_init__(self) -> None:
        if self.width < 8 or self.height < 8:
            raise ConfigError(f"render size must be at least 8x8, got {self.width}x{self.height} (--size)")
        ratio = self.control_hz / self.obs_hz
        if abs(ratio - round(ratio)) > 1e-9:
            raise ValueError(f"control_hz ({self.control_hz}) must be a multiple of obs_hz ({self.obs_hz})")
        sub = 1.0 / (self.control_hz * self.scene.timestep)
        if abs(sub - round(sub)) > 1e-6:
            raise ValueError(
                f"the physics timestep {self.scene.timestep} must divide the control period 1/{self.control_hz}"
            )

    @property
    def substeps(self) -> int:
        return round(1.0 / (self.control_hz * self.scene.timestep))


class SimClock:
    """Simulated time: ``now()`` is the physics time, ``sleep_until(t)`` steps the physics to t."""

    def __init__(self, robot: SimRobot) -> None:
        self._robot = robot

    def now(self) -> float:
        return float(self._robot.data.time)

    def sleep_until(self, t: float) -> None:
        self._robot.step_until(t)


class SimRobot:
    """A task scene with the robot in it. Implements FrameSource, JointSource and JointSink."""

    def __init__(self, task: SimTask, config: SimConfig | None = None, robot: RobotDescription | None = None) -> None:
        mj = import_mujoco()
        self._mj = mj
        self.task = task
        self.config = config or SimConfig()
        self.robot = robot or get_robot("robopanoptes")
        builder = SceneBuilder(
            robot=self.robot,
            actuators=self.config.actuators,
            appearance=self.config.appearance,
            options=self.config.scene,
            name=task.name,
        )
        task.build(builder)
        self.xml = builder.to_xml()
        self.model = builder.compile()
        self.data = mj.MjData(self.model)
        self.clock = SimClock(self)
        names = self.config.cameras if self.config.cameras is not None else self.robot.camera_names
        self._camera_names = list(names)
        jids = [mj.mj_name2id(self.model, mj.mjtObj.mjOBJ_JOINT, n) for n in self.robot.joint_names]
        self._qadr = np.array([self.model.jnt_qposadr[j] for j in jids])
        self._vadr = np.array([self.model.jnt_dofadr[j] for j in jids])
        self._limits = self.robot.joint_limits
        self._renderer = None
        self._view = None
        self._frames: list[Frame] | None = None
        self._frames_time = -1.0
        self._seq = 0
        self._target = np.zeros(self.robot.n_joints)
        self.seed: int | None = None

    # ---- episodes ------------------------------------------------------------------------------------
    def reset(self, seed: int) -> None:
        mj = self._mj
        self.seed = int(seed)
        mj.mj_resetData(self.model, self.data)
        self.task.reset(self.model, self.data, np.random.default_rng(self.seed))
        self._target = np.zeros(self.robot.n_joints)
        self.data.ctrl[:] = 0.0
        mj.mj_forward(self.model, self.data)
        self._settle(0.3)
        self._frames = None
        self._seq = 0

    def _settle(self, seconds: float) -> None:
        """Let objects come to rest; then restart the clock at zero."""
        n = int(round(seconds / self.model.opt.timestep))
        for _ in range(n):
            self._mj.mj_step(self.model, self.data)
        self.data.time = 0.0

    # ---- JointSource / JointSink ---------------------------------------------------------------
    def read_joints(self) -> JointState:
        return JointState(
            timestamp=float(self.data.time),
            position=self.data.qpos[self._qadr].copy(),
            velocity=self.data.qvel[self._vadr].copy(),
        )

    def command_joints(self, target: np.ndarray) -> None:
        target = np.asarray(target, dtype=float)
        if target.shape != (self.robot.n_joints,) or not np.isfinite(target).all():
            raise ValueError(f"joint targets must be {self.robot.n_joints} finite numbers, got {target!r}")
        self._target = np.clip(target, self._limits[:, 0], self._limits[:, 1])
        self.data.ctrl[: self.robot.n_joints] = self._target

    @property
    def target(self) -> np.ndarray:
        return self._target.copy()

    # ---- FrameSource -----------------------------------------------------------------------------
    @property
    def camera_names(self) -> Sequence[str]:
        return self._camera_names

    def latest_frames(self) -> list[Frame]:
        """Render every camera now (once per physics time; later calls return the same frames)."""
        t = float(self.data.time)
        if self._frames is None or t != self._frames_time:
            images = self.render()
            self._seq += 1
            self._frames = [
                Frame(camera=name, timestamp=t, image=images[i], seq=self._seq)
                for i, name in enumerate(self._camera_names)
            ]
            self._frames_time = t
        return list(self._frames)

    def render(self, cameras: Sequence[str] | None = None) -> np.ndarray:
        from panoptes.sim.render import MultiCameraRenderer

        if cameras is not None and list(cameras) != self._camera_names:
            with MultiCameraRenderer(self.model, cameras, self.config.width, self.config.height) as r:
                return r.render(self.data)
        if self._renderer is None:
            self._renderer = MultiCameraRenderer(
                self.model, self._camera_names, self.config.width, self.config.height, self.config.scene.shadows
            )
        return self._renderer.render(self.data)

    def view(self, camera: str = "top_down", size: int = 160) -> np.ndarray:
        """One camera at its own size, for people (contact sheets); kept apart from the policy's cameras."""
        from panoptes.sim.render import MultiCameraRenderer

        key = (camera, size)
        if self._view is None or self._view[0] != key:
            if self._view is not None:
                self._view[1].close()
            self._view = (key, MultiCameraRenderer(self.model, [camera], size, size))
        return self._view[1].render(self.data)[0]

    # ---- time ------------------------------------------------------------------------------------
    def step_control(self) -> None:
        """Advance one control period."""
        for _ in range(self.config.substeps):
            self._mj.mj_step(self.model, self.data)

    def step_until(self, t: float) -> None:
        dt = self.model.opt.timestep
        while self.data.time < t - 0.5 * dt:
            self._mj.mj_step(self.model, self.data)

    def score(self) -> TaskScore:
        return self.task.score(self.model, self.data)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self._view is not None:
            self._view[1].close()
            self._view = None

    def __enter__(self) -> SimRobot:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
