"""``sim eval``'s benchmark as a Gymnasium environment: one ``step`` is one observation period.

The scene, the camera faults, the observation assembler, the chunk schedule, the limits on the targets
and the score are sim eval's own (``sim.evaluate.scenario_robot``, ``episode_observer``, ``COMPLETE``;
``runtime.runner.chunk_due``, ``limit_target``). ``reset(seed=k)`` builds the scene sim eval builds for
its seed k. ``step(action)`` is what sim eval's chunk runner does with a policy whose chunks hold one
action (T_p = T_a = 1): the action is the target of the period's control ticks (30 Hz), from the tick
the runner would take it, each tick at most ``max_velocity / 30`` from the previous target and inside
the joint limits; the episode ends at the tick where the score reaches 1 or the task's time runs out,
as the runner ends it.

Time is simulated, so an episode runs as fast as the CPU renders and steps it; nothing waits on a clock.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np

from panoptes.errors import ConfigError
from panoptes.gym.config import GymConfig
from panoptes.gym.spaces import AGENT_POS, CAMERA_POSE, CAMERA_VALID, PIXELS, action_space, observation_space
from panoptes.runtime.runner import RunnerConfig, chunk_due, limit_target
from panoptes.sim.evaluate import COMPLETE, episode_observer, scenario_robot

FIRST_UNSEEDED = 100_000  # seeds drawn for reset() start here, apart from collection's small seeds


class PanoptesEnv(gymnasium.Env):
    """A simulated RoboPanoptes task. Keyword arguments are ``GymConfig``'s fields, plus ``render_mode``
    (``"rgb_array"``: ``render()`` returns the camera mosaic of ``panoptes.viz``)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, render_mode: str | None = None, **options: Any) -> None:
        from panoptes.robot.kinematics import CameraKinematics
        from panoptes.robot.registry import get_robot
        from panoptes.sim.backend import default_gl
        from panoptes.sim.scenarios import get_scenario

        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ConfigError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        try:
            self.config = GymConfig(**options)
        except TypeError as e:  # an unknown keyword
            raise ConfigError(f"{e}; the options are GymConfig's fields (panoptes.gym.config)") from e
        default_gl()  # before pytorch-kinematics imports mujoco
        cfg = self.config
        self.render_mode = render_mode
        self.robot = get_robot(cfg.robot)
        self.camera_names = cfg.cameras_for(self.robot)
        self.scenario = get_scenario(cfg.scenario)
        self.sim = scenario_robot(cfg.task, self.scenario, self.robot, self.camera_names, cfg.width, cfg.height,
                                  cfg.task_overrides)  # fmt: skip
        self.runner_config = RunnerConfig(control_hz=self.sim.config.control_hz, action_hz=self.sim.config.obs_hz)
        self.per_obs = round(self.sim.config.control_hz / self.sim.config.obs_hz)
        self.episode_seconds = self.sim.task.episode_seconds
        self.action_space = action_space(self.robot)
        self.observation_space = observation_space(self.robot, self.camera_names, cfg.width, cfg.height)
        self._kinematics = CameraKinematics(self.robot, self.camera_names)
        self._limits = self.robot.joint_limits
        self.eval_seed: int | None = None
        self._frames = None
        self._assembler = None
        self._last = np.zeros(self.robot.n_joints)
        self._action, self._action_start = self._last, None
        self._tick = 0
        self._score = 0.0
        self._success = False
        self._over = True
        self._velocity_limited = 0
        self._mosaic = None
        self._view = None

    # ---- episodes ------------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """``seed`` is sim eval's episode seed (its ``--seed``); without one, the next seed is drawn from
        the environment's generator (seeded by the last ``seed`` given, at random before any)."""
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0):
            raise ConfigError(f"seed must be a whole number >= 0, got {seed!r}")
        if options:
            raise ConfigError(f"reset takes no options, got {sorted(options)}; choose them when making the env")
        super().reset(seed=seed)
        self.eval_seed = int(seed) if seed is not None else int(self.np_random.integers(FIRST_UNSEEDED, 2**31))
        sim = self.sim
        sim.reset(self.eval_seed)
        self._frames, self._assembler = episode_observer(
            sim, self.eval_seed, self.scenario, self.camera_names, 1, self.config.blink_mode,
            self.config.max_frame_age_s,
        )  # fmt: skip
        self._last = np.asarray(sim.read_joints().position, dtype=float)
        self._action, self._action_start = self._last, None  # what executes, and its observation's time
        self._tick = 0
        self._velocity_limited = 0
        self._score, self._success = self._measure()
        self._over = False
        if self._mosaic is not None:
            self._mosaic.reset()
        return self._observe(), self._info()

    def step(self, action):
        """``action`` (J joint targets, model radians) as the target of one observation period's ticks."""
        self._check_running()
        action = self._checked(action)
        cfg = self.runner_config
        dt, dt_a = 1.0 / cfg.control_hz, 1.0 / cfg.action_hz
        # The runner's schedule for chunks of one action: the new action replaces the one executing at
        # the tick nearest the time its chunk is due, measured from the time the executing one's
        # observation was sampled (the clock's reading, a little ahead of the tick once the physics
        # time drifts). Not due within this period, it would never have been asked for: the next
        # observation's is.
        pending, observed_at = action, self._assembler.history[-1].time
        terminated = truncated = False
        for _ in range(self.per_obs):
            if pending is not None and chunk_due(self._tick * dt, self._action_start, 1, dt_a, dt):
                self._action, self._action_start, pending = pending, observed_at, None
            target, slowed = limit_target(self._action, self._last, self._limits, cfg.max_velocity, dt)
            self.sim.command_joints(target)
            self._last = target
            self._velocity_limited += slowed
            self._tick += 1
            t = self._tick * dt
            if t >= self.episode_seconds - 1e-9:  # the runner's last tick: its target is never simulated
                truncated = True
                break
            self.sim.clock.sleep_until(t)
            if self.sim.score().score >= COMPLETE:  # checked at every control tick, as sim eval's stop()
                terminated = True
                break
        return self._finish_step(terminated, truncated)

    def expert_step(self, episode) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        """One observation period with the task's scripted expert in control instead of an action:
        ``episode`` (``panoptes.sim.collect.ExpertEpisode`` on ``self.sim``, made after ``reset``)
        commands every control tick, as sim eval's expert row does. ``panoptes.gym.ExpertAgent``
        wraps this."""
        self._check_running()
        terminated = truncated = False
        for _ in range(self.per_obs):
            episode.tick()
            self._last = self.sim.target
            self._tick = episode.ticks
            if self.sim.score().score >= COMPLETE:
                terminated = True
                break
            if episode.over:
                truncated = True
                break
        return self._finish_step(terminated, truncated)

    def _finish_step(self, terminated: bool, truncated: bool):
        before = self._score
        self._score, self._success = self._measure()
        self._over = terminated or truncated
        return self._observe(), self._score - before, terminated, truncated, self._info()

    def _checked(self, action) -> np.ndarray:
        a = np.asarray(action, dtype=float)
        if a.shape != (self.robot.n_joints,) or not np.isfinite(a).all():
            raise ConfigError(
                f"an action is {self.robot.n_joints} finite joint targets in model radians, got {action!r}"
            )
        return a

    def _check_running(self) -> None:
        if self._over:
            raise ConfigError("the episode is over (or never started): call reset() before step()")

    def _measure(self) -> tuple[float, bool]:
        s = self.sim.score()
        return float(s.score), bool(s.success)

    def _observe(self) -> dict[str, Any]:
        import torch

        step = self._assembler.sample()
        with torch.inference_mode():
            poses = self._kinematics(torch.from_numpy(step.joints[None]))[0]  # (N_cam, 9)
        return {
            PIXELS: {name: step.images[k] for k, name in enumerate(self.camera_names)},
            AGENT_POS: step.joints.copy(),
            CAMERA_POSE: poses.numpy().astype(np.float32),
            CAMERA_VALID: step.camera_valid.astype(np.int8),
        }

    def _info(self) -> dict[str, Any]:
        stats = self._frames.stats
        return {
            "score": self._score,
            "success": self._success,
            "eval_seed": self.eval_seed,
            "time_s": float(self.sim.data.time),
            "faults": {"dropped": stats.dropped, "delayed": stats.delayed, "camera_steps": stats.steps},
            "velocity_limited": self._velocity_limited,
        }

    # ---- pictures --------------------------------------------------------------------------------
    def render(self):
        """The camera mosaic of the newest observation (``panoptes.viz``), RGB uint8."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() needs render_mode='rgb_array' when the environment is made")
            return None
        from panoptes.viz.mosaic import MosaicFrame, MosaicRenderer

        if self._assembler is None or not self._assembler.history:
            raise ConfigError("nothing to render yet: call reset() first")
        if self._mosaic is None:
            self._mosaic = MosaicRenderer(self.robot, duration_s=self.episode_seconds)
        step = self._assembler.history[-1]
        frame = MosaicFrame(
            time=step.time, cameras=self.camera_names, images=step.images,
            masked=step.masked, joints=step.joints, target=self._last,
            top_down=self._top_down(), score=self._score, title=f"{self.config.task} seed {self.eval_seed}",
        )  # fmt: skip
        return self._mosaic.render(frame)

    def _top_down(self) -> np.ndarray | None:
        """The external view for the mosaic's top-down tile, when the agent does not observe it."""
        external = [c.name for c in self.robot.external_cameras]
        if not external or external[0] in self.camera_names:
            return None
        if self._view is None:
            from panoptes.sim.episode_video import top_down_view

            self._view = top_down_view(self.sim)
        return self._view.render()

    def close(self) -> None:
        if self._view is not None:
            self._view.close()
            self._view = None
        self.sim.close()
