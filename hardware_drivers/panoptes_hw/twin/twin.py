"""``SimTwin``: a MuJoCo task scene (``panoptes.sim``) stepped in wall-clock time behind two
emulated servo chains and the twin cameras.

- Follower chain: the project's emulator (control table, errors, timing), whose servos take their
  present position, velocity, current, temperature and voltage from the simulation; the Goal
  Position written over the bus is the simulated actuator's target, and a servo with its torque
  off is limp in the simulation too (its actuator's gain is zero). Temperature follows a first-
  order thermal model of the actuator force, so an overheat can also be injected (``overheat``).
- Leader chain: torque-off servos held "by hand" along the task's scripted expert, which reads the
  simulated scene as it acts, so ``panoptes teleop record`` records expert demonstrations.
- Cameras: rendered every ``1 / camera_hz`` s into the twin's shared memory (``twin/cameras.py``).
- Episodes: ``task.episode_seconds`` of simulated time (a rollout's ends early when the task is
  complete, as ``panoptes sim eval`` ends a policy's episode) from a seed, starting when the follower
  holds torque at home (without the expert leader: the first time it does after its torque was off,
  so each rollout gets one episode); at the end the score (the task's ``score``, as ``panoptes sim
  eval`` reports it) is logged and kept, and the next seed waits for the follower.

The run directory holds ``follower`` and ``leader`` (links to the two ptys) and ``cameras.json``:
``configs/twin.yaml`` points the unchanged ``teleop`` and ``rollout`` commands at them.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from dataclasses import dataclass, field
from multiprocessing import shared_memory
from pathlib import Path

import numpy as np

from panoptes_hw.dynamixel.control_table import Reg, get_control_table
from panoptes_hw.emulator import EmulatorConfig, ServoChain
from panoptes_hw.twin.cameras import TwinCameraControl

logger = logging.getLogger(__name__)

HOME_TOLERANCE = 0.05  # rad: the simulated arm counts as at home (the reset pose) within this
STALL_CURRENT_MA = 1800.0  # XC330-M288 at 5 V: the actuator's force limit draws this much


@dataclass(kw_only=True)
class TwinConfig:
    task: str = "sweep-easy"
    seed: int = 0
    episodes: int | None = None  # stop after this many; None: until stopped
    task_overrides: dict = field(default_factory=dict)  # e.g. {"episode_seconds": 5.0}
    width: int = 96
    height: int = 96
    cameras: tuple[str, ...] | None = None  # default: every camera of the robot (21 body + top-down)
    camera_hz: float = 10.0
    control_hz: float = 30.0
    run_dir: str = "/tmp/panoptes-twin"
    expert_leader: bool = True
    ambient_c: float = 30.0
    heat_c_per_s: float = 0.5  # heating rate at the actuator's force limit
    cool_tau_s: float = 120.0
    supply_v: float = 5.0


@dataclass
class TwinStats:
    ticks: int = 0
    late_ticks: int = 0  # control periods the simulation could not keep up with
    frames: int = 0
    wall_s: float = 0.0
    sim_s: float = 0.0
    scores: list[dict] = field(default_factory=list)  # {"seed", "score", "success"} per finished episode

    @property
    def real_time_factor(self) -> float:
        return self.sim_s / self.wall_s if self.wall_s > 0 else 0.0


def make_expert(task, env, seed: int):
    """The task's scripted expert for ``seed``, made as ``panoptes sim collect`` makes it (the one
    place the twin gets an expert)."""
    from panoptes.sim.experts import make_expert as registered_expert

    expert = registered_expert(task, np.random.default_rng(seed + 7919))
    expert.reset(env.model, env.data, env.read_joints().position)
    return expert


class SimTwin:
    def __init__(self, config: TwinConfig | None = None) -> None:
        from panoptes.sim.env import SimConfig, SimRobot
        from panoptes.sim.tasks import get_task

        self.config = c = config or TwinConfig()
        self.task = get_task(c.task, **c.task_overrides)
        robot_cams = None if c.cameras is None else tuple(c.cameras)
        self.env = SimRobot(
            self.task, SimConfig(width=c.width, height=c.height, control_hz=c.control_hz, cameras=robot_cams)
        )
        self.robot = self.env.robot
        self.table = get_control_table("XC330-M288-T")
        n = self.robot.n_joints
        ids = tuple(range(n))
        self.follower = ServoChain(EmulatorConfig(ids=ids, input_voltage_v=c.supply_v))
        self.leader = ServoChain(EmulatorConfig(ids=ids, input_voltage_v=c.supply_v))
        self.run_dir = Path(c.run_dir)
        self.stats = TwinStats()
        self.temperature = np.full(n, c.ambient_c)
        self._q = np.zeros(n)
        self._qd = np.zeros(n)
        self._force = np.zeros(n)
        model = self.env.model
        self._gain = model.actuator_gainprm[:n, 0].copy()
        self._bias = model.actuator_biasprm[:n, :3].copy()
        self._limp = np.zeros(n, dtype=bool)
        self._force_limit = np.maximum(np.abs(model.actuator_forcerange[:n]).max(axis=1), 1e-6)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._ready = threading.Event()
        self.done = threading.Event()  # the configured number of episodes is over
        self._thread: threading.Thread | None = None
        self.cameras: TwinCameraControl | None = None
        self.expert = None
        self.seed = c.seed
        self.episode = 0
        self.error: BaseException | None = None
        self.phase = "wait"  # wait -> episode -> homing -> (next seed) episode ...
        # Without the expert leader (rollouts), an episode starts only after the follower's torque
        # has been off since the last one: each rollout (torque on, slowly home, then the policy)
        # gets an episode of its own, and a rollout that never connects gets none.
        self._armed = True

    # ---- ticks <-> radians (identity calibration: configs/calibration/emulated_identity*.json) ----
    def to_ticks(self, radians: np.ndarray) -> np.ndarray:
        return self.table.ticks_per_turn / 2 + np.asarray(radians) / self.table.radians_per_tick

    def to_radians(self, ticks: np.ndarray) -> np.ndarray:
        return (np.asarray(ticks, dtype=np.float64) - self.table.ticks_per_turn / 2) * self.table.radians_per_tick

    # ---- lifecycle ---------------------------------------------------------------------------------
    def start(self) -> SimTwin:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.follower.start()
        self.leader.start()
        for name, chain in (("follower", self.follower), ("leader", self.leader)):
            link = self.run_dir / name
            link.unlink(missing_ok=True)
            os.symlink(chain.port, link)
        for k, s in enumerate(self.follower._servos):
            s.drive = lambda servo, k=k: self._drive(k, servo)
        self.env.reset(self.seed)  # the scene of the first seed; its episode starts when the follower holds
        self._snapshot()
        self._start_renderer()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="sim-twin", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout=120.0) or self.error is not None:
            self.stop()
            raise RuntimeError(f"the twin did not start: {self.error or 'no first frame within 120 s'}")
        return self

    def _start_renderer(self) -> None:
        import multiprocessing as mp

        from panoptes_hw.twin.render_process import QPOS, render_main

        c = self.config
        meta = self.run_dir / "cameras.json"
        meta.unlink(missing_ok=True)
        self._block = shared_memory.SharedMemory(create=True, size=8 * (QPOS + self.env.model.nq))
        self._request = np.ndarray((QPOS + self.env.model.nq,), np.float64, buffer=self._block.buf)
        self._request[:] = 0.0
        sim = {"width": c.width, "height": c.height, "control_hz": c.control_hz}
        self._renderer = mp.get_context("spawn").Process(
            target=render_main, name="twin-renderer", daemon=True,
            args=(c.task, dict(c.task_overrides), sim, list(self.env.camera_names), self._block.name, str(meta), os.getpid()),
        )  # fmt: skip
        self._renderer.start()
        deadline = time.monotonic() + 120.0
        while not meta.exists():
            if not self._renderer.is_alive() or time.monotonic() > deadline:
                code = self._renderer.exitcode
                self._stop_renderer()
                raise RuntimeError(f"the twin's renderer did not start (exit code {code})")
            time.sleep(0.05)
        self.cameras = TwinCameraControl(meta)

    def _stop_renderer(self) -> None:
        if getattr(self, "_renderer", None) is None:
            return
        self._request[0] = 1.0  # STOP
        self._renderer.join(timeout=10.0)
        if self._renderer.is_alive():
            self._renderer.kill()
        self._renderer = None
        del self._request
        self._block.close()
        self._block.unlink()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self.cameras is not None:
            self.cameras.close()
            self.cameras = None
        self._stop_renderer()
        self.env.close()
        self.follower.stop()
        self.leader.stop()
        for name in ("follower", "leader"):
            (self.run_dir / name).unlink(missing_ok=True)

    def __enter__(self) -> SimTwin:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ---- faults ------------------------------------------------------------------------------------
    def overheat(self, joint: int, celsius: float) -> None:
        """Heat one joint's servo; above its Temperature Limit it shuts down as the firmware does."""
        with self._lock:
            self.temperature[joint] = float(celsius)

    def stall_camera(self, camera: str, seconds: float) -> None:
        assert self.cameras is not None
        self.cameras.stall(camera, seconds)

    def kill_camera(self, camera: str, dead: bool = True) -> None:
        assert self.cameras is not None
        self.cameras.kill(camera, dead)

    # ---- the follower's servos read the simulation -------------------------------------------------
    def _drive(self, k: int, servo) -> float:
        with self._lock:
            q, qd, force, temp = self._q[k], self._qd[k], self._force[k], self.temperature[k]
        servo.position = float(self.to_ticks(q))
        servo.velocity = float(qd / self.table.radians_per_tick)
        servo.temperature = float(temp)
        servo.voltage = self.config.supply_v - 0.05 * abs(force) / self._force_limit[k]  # a little sag
        return float(force / self._force_limit[k] * STALL_CURRENT_MA)

    # ---- the simulation loop -----------------------------------------------------------------------
    def _reset(self, seed: int) -> None:
        self.seed = seed
        self.env.reset(seed)
        self.expert = make_expert(self.task, self.env, seed) if self.config.expert_leader else None
        self._snapshot()
        self._leader_follows()

    def _snapshot(self) -> None:
        state = self.env.read_joints()
        n = self.robot.n_joints
        with self._lock:
            self._q = state.position.copy()
            self._qd = state.velocity.copy()
            self._force = self.env.data.actuator_force[:n].copy()

    def _leader_follows(self) -> None:
        if self.expert is None:
            return
        target = np.clip(self.expert.act(self.env.model, self.env.data), *self.robot.joint_limits.T)
        self.leader.set_hand_positions(self.to_ticks(target))

    def _apply_goals(self) -> None:
        """Goal Position and Torque Enable of the follower's servos -> the simulated actuators."""
        model, n = self.env.model, self.robot.n_joints
        with self.follower._lock:
            goals = np.array([s._get(Reg.GOAL_POSITION) for s in self.follower._servos], dtype=np.float64)
            on = np.array([s.torque_on for s in self.follower._servos])
        target = np.clip(self.to_radians(goals), *self.robot.joint_limits.T)
        limp = ~on
        if (limp != self._limp).any():
            model.actuator_gainprm[:n, 0] = np.where(limp, 0.0, self._gain)
            model.actuator_biasprm[:n, :3] = np.where(limp[:, None], 0.0, self._bias)
            self._limp = limp
        self.env.data.ctrl[:n] = np.where(limp, self._q, target)

    def _heat(self, dt: float) -> None:
        c = self.config
        load = (self._force / self._force_limit) ** 2
        with self._lock:
            self.temperature += dt * (c.heat_c_per_s * load - (self.temperature - c.ambient_c) / c.cool_tau_s)

    def _publish_frames(self) -> None:
        """Ask the renderer for a frame of the present state (it renders while the physics goes on)."""
        from panoptes_hw.twin.render_process import QPOS, REQUEST, SEED

        req = self._request
        req[SEED] = self.seed
        req[QPOS:] = self.env.data.qpos
        req[REQUEST] += 1
        self.stats.frames += 1

    def _end_episode(self) -> None:
        sc = self.env.score()
        self.stats.scores.append({"seed": self.seed, "score": float(sc.score), "success": bool(sc.success)})
        logger.warning(
            "twin episode %d (seed %d): score %.3f, success %s", self.episode, self.seed, sc.score, sc.success
        )
        self.episode += 1
        if self.config.episodes is not None and self.episode >= self.config.episodes:
            self.done.set()  # the simulation goes on (the arm holds) until stop()

    def _episode_over(self) -> bool:
        """Before its time is up: the expert leader is done, or (a rollout) the task is complete, the
        rule ``panoptes sim eval`` ends a policy's episode by."""
        if self.expert is not None:
            return self.expert.done
        return not self.config.expert_leader and self.env.score().score >= 1.0

    def _follower_torque(self) -> np.ndarray:
        """Torque Enable of each follower servo, as the bus last set it."""
        with self.follower._lock:
            return np.array([s.torque_on for s in self.follower._servos])

    def follower_holding(self) -> bool:
        """Some follower servo has its torque on: a rollout or teleop session is still driving it."""
        return bool(self._follower_torque().any())

    def _follower_ready(self) -> bool:
        """The follower holds torque and the simulated arm is at home: an episode may start. Without
        the expert leader, also only once the torque has been off since the last episode."""
        on = bool(self._follower_torque().all())
        if not on:
            self._armed = True
        return on and float(np.abs(self._q).max()) < HOME_TOLERANCE and (self.config.expert_leader or self._armed)

    def _run(self) -> None:
        """Phases: WAIT (the leader at home until the follower holds torque at home), EPISODE (the
        expert leads for ``episode_seconds``, then the score), HOMING (the leader back home), and
        WAIT again for the next seed. The simulation runs through all of them."""
        c = self.config
        period = 1.0 / c.control_hz
        frame_every = max(1, round(c.control_hz / c.camera_hz))
        episode_ticks = int(round(self.task.episode_seconds * c.control_hz))
        tick_in_episode = 0
        home = np.zeros(self.robot.n_joints)
        try:
            self._publish_frames()
            self._ready.set()
            t0 = t_next = time.monotonic()
            while not self._stop.is_set():
                self._apply_goals()
                self.env.step_control()
                self._snapshot()
                self._heat(period)
                if self.done.is_set():
                    self.leader.set_hand_positions(self.to_ticks(home))
                elif self.phase == "episode":
                    self._leader_follows()
                    tick_in_episode += 1
                    if tick_in_episode >= episode_ticks or self._episode_over():
                        self._end_episode()
                        self.phase, tick_in_episode = "homing", 0
                        self.seed += 1
                else:
                    self.leader.set_hand_positions(self.to_ticks(home))
                    if self._follower_ready():
                        self._reset(self.seed)
                        self.phase, self._armed = "episode", False
                self.stats.ticks += 1
                self.stats.sim_s += period
                if self.stats.ticks % frame_every == 0:
                    self._publish_frames()
                t_next += period
                now = time.monotonic()
                self.stats.wall_s = now - t0
                if now > t_next + period:
                    self.stats.late_ticks += 1
                    t_next = now  # run slower than real time rather than in bursts
                else:
                    time.sleep(max(0.0, t_next - now))
        except BaseException as e:  # kept for the caller: a twin that died must not look alive
            self.error = e
            logger.exception("the twin's simulation loop failed")
            self._ready.set()
            raise
