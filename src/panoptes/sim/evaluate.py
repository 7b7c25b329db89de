"""Closed-loop evaluation in simulation, through the same runtime a hardware rollout uses.

``evaluate(policy, EvalConfig)`` runs N episodes of a task under a scenario: the simulated robot is
the FrameSource/JointSource/JointSink, camera faults wrap its frames (runtime/faults.py), the
observation assembler and chunk runner (runtime/) drive the policy. The result goes to a JSON file,
to MLflow, and each episode gets a contact sheet of top-down frames (PNG) a person can look at.

The policy is a checkpoint path, an object with the ChunkPolicy protocol, one of the reference
rows: ``expert`` (the scripted expert with privileged state, the upper bound) and ``do-nothing``
(holds its pose, the lower bound), or, with ``EvalConfig.policy_server``, a policy server
(``panoptes serve``) reached through ``panoptes.serve.client.RemotePolicy``.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from panoptes import signals, threads
from panoptes.data.writer import atomic_write_text
from panoptes.locks import FolderLock
from panoptes.robot.description import RobotDescription
from panoptes.robot.registry import get_robot
from panoptes.runtime.faults import FaultyFrameSource
from panoptes.runtime.observer import ObservationAssembler
from panoptes.runtime.runner import ChunkPolicy, ChunkRunner, HoldPolicy, RunnerConfig
from panoptes.signals import Interrupted
from panoptes.sim.env import SimConfig, SimRobot
from panoptes.sim.scenarios import Scenario, get_scenario

EXPERT = "expert"
DO_NOTHING = "do-nothing"
SHEET_CAMERA = "top_down"
COMPLETE = 1.0  # a policy's episode stops once the task's score reaches this
VIDEO_EPISODES = ("all", "extremes")
log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class EvalConfig:
    task: str = "sweep"
    robot: str = "robopanoptes"  # for reference rows and policy objects; a checkpoint brings its own
    scenario: str = "nominal"
    episodes: int = 10
    seed: int = 100_000  # episode k uses seed + k; collection uses small seeds, so they never meet
    width: int = 96
    height: int = 96
    task_overrides: dict[str, Any] = field(default_factory=dict)
    out_dir: str = "outputs/eval"
    sheets: bool = True
    sheet_every_s: float = 1.0
    sheet_size: int = 160
    videos: bool = True  # an H.264 mosaic video per episode (viz/), logged with the run
    # which episodes keep their video: "all", or "extremes": only the best and the worst so far (the
    # others' frames are dropped undrawn: the drawing and encoding is most of a video's cost)
    video_episodes: str = "all"
    progress: bool = True  # one line per episode on stderr, with the running score
    mlflow_uri: str | None = None
    experiment: str = "panoptes-eval"
    variant: str | None = None  # the row label in reports; default from the checkpoint's config
    T_a: int | None = None
    asynchronous: bool = False
    precision: str = "auto"  # the engine's: auto (bf16 only where it is faster), fp32 or bf16
    max_frame_age_s: float = 1.0
    blink_mode: str | None = None  # default: the checkpoint's; "mask" for reference rows
    tags: dict[str, str] = field(default_factory=dict)  # extra MLflow tags, e.g. the training seed
    policy_server: str | None = None  # HOST:PORT of `panoptes serve`, in place of a checkpoint
    token_file: str | None = None  # the server's token (default: $PANOPTES_SERVE_TOKEN)
    policy_timeout_s: float = 3.0  # a chunk not answered by then: the episode holds and stops

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes}")
        if self.video_episodes not in VIDEO_EPISODES:
            raise ValueError(f"video_episodes must be one of {list(VIDEO_EPISODES)}, got {self.video_episodes!r}")
        if self.policy_timeout_s <= 0:
            raise ValueError(f"policy_timeout_s must be > 0, got {self.policy_timeout_s}")
        get_scenario(self.scenario)  # raises with the known names


@dataclass
class EpisodeResult:
    seed: int
    score: float
    success: bool
    seconds: float
    sheet: str | None = None
    video: str | None = None
    video_s: float = 0.0  # what the video cost: top-down renders, drawing, encoding
    stats: dict[str, Any] = field(default_factory=dict)


def resolve_policy(
    spec: str | ChunkPolicy, cfg: EvalConfig
) -> tuple[ChunkPolicy | str, str, str, RobotDescription | None]:
    """-> (policy or reference name, variant label, blink mode, the robot a checkpoint was trained for)."""
    if cfg.policy_server:
        from panoptes.serve.client import RemotePolicy

        robot = get_robot(cfg.robot)  # its joint limits check every action the server sends
        remote = RemotePolicy.connect(
            cfg.policy_server, robot, token_file=cfg.token_file, timeout_s=cfg.policy_timeout_s
        )
        return remote, cfg.variant or remote.variant, cfg.blink_mode or remote.blink_mode, robot
    if not isinstance(spec, str):
        return spec, cfg.variant or type(spec).__name__, cfg.blink_mode or "mask", None
    if spec in (EXPERT, DO_NOTHING):
        return spec, cfg.variant or spec, cfg.blink_mode or "mask", None
    from panoptes.policy.inference import InferenceConfig, InferenceEngine
    from panoptes.training.checkpoint import load_policy

    loaded = load_policy(spec)
    blink = cfg.blink_mode or getattr(getattr(loaded.cfg.blink, "mode", None), "value", "mask")
    # The deployment path (bf16 where the CPU has AMX, cached cross-attention K/V, rolling feature cache).
    # The runner prefetches the older step of each chunk's window, so a chunk call encodes one step.
    engine = InferenceEngine(loaded.policy, InferenceConfig(precision=cfg.precision))
    return engine, cfg.variant or loaded.cfg.name, blink, loaded.robot


def evaluate(spec: str | ChunkPolicy | None, cfg: EvalConfig) -> dict[str, Any]:
    """``spec`` is None exactly when ``cfg.policy_server`` names the policy."""
    if (spec is None) != bool(cfg.policy_server):
        raise ValueError(f"give a policy or a policy server, not both or neither (got {spec!r}, {cfg.policy_server!r})")
    from panoptes.sim.backend import default_gl

    default_gl()  # before the policy's kinematics import mujoco
    threads.configure(why="evaluation")  # the free cores, unless chosen already

    scenario = get_scenario(cfg.scenario)
    policy, variant, blink, trained_for = resolve_policy(spec, cfg)
    robot = trained_for or get_robot(cfg.robot)
    if policy == DO_NOTHING:
        policy = HoldPolicy(camera_names=[robot.cameras[0].name])  # RoboPanoptes: head_tip
    cameras = () if policy == EXPERT else tuple(policy.camera_names)
    out = result_dir(cfg, variant)
    out.mkdir(parents=True, exist_ok=True)
    with lock_result_dir(out):  # before partial.json is read or MLflow is told anything
        partial = PartialRollouts(out, spec, cfg)
        episodes = partial.read()
        if episodes and cfg.progress:
            print(f"[{cfg.task}/{cfg.scenario}/{variant}] {len(episodes)}/{cfg.episodes} rollouts already in "
                  f"{partial.path}: continuing at seed {cfg.seed + len(episodes)}", file=sys.stderr, flush=True)  # fmt: skip
        env = scenario_robot(cfg.task, scenario, robot, cameras, cfg.width, cfg.height, cfg.task_overrides)
        try:
            _rollouts(env, policy, cfg, blink, scenario, out, episodes, partial, f"{cfg.task}/{cfg.scenario}/{variant}")
        finally:
            env.close()
            if cfg.policy_server:
                policy.close()
        scores = np.array([e.score for e in episodes])
        result = {
            "task": cfg.task,
            "scenario": cfg.scenario,
            "variant": variant,
            "policy": _policy_label(spec, cfg),
            "blink_mode": blink,
            "score_mean": float(scores.mean()),
            "score_std": float(scores.std()),
            "success_rate": float(np.mean([e.success for e in episodes])),
            "episodes": [asdict(e) for e in episodes],
            "config": asdict(cfg),
        }
        path = out / "result.json"
        with signals.held():  # the result replaces partial.json in one step
            atomic_write_text(path, json.dumps(result, indent=1))
            partial.path.unlink(missing_ok=True)
        result["json"] = str(path)
        if cfg.mlflow_uri:
            log_to_mlflow(result, cfg.mlflow_uri, cfg.experiment, out)
    return result


def lock_result_dir(out: Path) -> FolderLock:
    """One evaluation writes a result folder: a second would overwrite ``result.json`` and give MLflow
    two runs for one cell."""
    return FolderLock.acquire(
        out,
        busy="{root} is being written by another evaluation ({holder}); two into one folder keep only the "
        "last result.json and log the cell to MLflow twice",
        hint="wait for it to finish (or stop it), or give another --out",
    )


def _rollouts(env, policy, cfg: EvalConfig, blink, scenario, out: Path, episodes: list, partial, what: str) -> None:
    """Run the rollouts ``episodes`` (those partial.json kept) does not hold yet, committing each to
    partial.json as it finishes. A signal keeps the finished ones; the rollout it cut short leaves no file."""
    view = _top_down_view(env, cfg)
    files: tuple[Path | None, Path | None] = (None, None)
    try:
        for k in range(len(episodes), cfg.episodes):
            seed = cfg.seed + k
            sheet = out / f"episode{k:03d}_seed{seed}.png" if cfg.sheets else None
            video = out / f"episode{k:03d}_seed{seed}.mp4" if cfg.videos else None
            files = (sheet, video)
            held: list = [] if video is not None and cfg.video_episodes == "extremes" else None
            if policy == EXPERT:
                ep = _expert_episode(env, seed, cfg, sheet, (video, view, held))
            else:
                ep = _policy_episode(env, policy, seed, cfg, blink, scenario, sheet, (video, view, held))
            if held:
                _keep_extreme_videos(held[0], ep, episodes)
            with signals.held():  # the rollout counts once partial.json holds it
                episodes.append(ep)
                partial.write(episodes)
                files = (None, None)
            if cfg.progress:
                print_progress(k, cfg.episodes, ep, episodes, what)
    except Interrupted as e:  # keep the finished rollouts, and say how to run the rest
        for f in files:  # the rollout in progress: its video (closed on the way out) and sheet
            if f is not None:
                f.unlink(missing_ok=True)
        if episodes:
            e.kept.append(f"{len(episodes)} finished rollout(s) in {partial.path}")
        e.resume = f"the same command: it keeps those and runs the other {cfg.episodes - len(episodes)}"
        raise
    finally:
        if view is not None:
            view.close()


def _keep_extreme_videos(video, ep: EpisodeResult, before: list[EpisodeResult]) -> None:
    """``video_episodes="extremes"``: the new episode's held video is drawn only when it is the best or
    the worst so far (the first of equal scores); the video it displaces is removed."""
    scores = [e.score for e in before] + [ep.score]
    keep = {int(np.argmax(scores)), int(np.argmin(scores))}
    if len(before) in keep:
        video.video.release()
        ep.video, ep.video_s = str(video.close()), video.seconds
    else:
        video.video.drop()
        video.close()
    for k, e in enumerate(before):
        if k not in keep and e.video is not None:
            Path(e.video).unlink(missing_ok=True)
            e.video = None


class PartialRollouts:
    """``partial.json``: the finished rollouts of an evaluation not yet complete, rewritten atomically
    after each one. An evaluation with the same policy and the same settings (``EvalConfig``; for a
    checkpoint file also its size and time) continues from it; ``result.json`` replaces it at the end.
    Rollouts of other settings are left out, and replaced by this evaluation's own."""

    def __init__(self, out: Path, spec, cfg: EvalConfig) -> None:
        self.path = out / "partial.json"
        self.cfg = cfg
        self.key = {"policy": _policy_identity(spec), "config": json.loads(json.dumps(asdict(cfg)))}

    def read(self) -> list[EpisodeResult]:
        if self.key["policy"] is None:  # a policy object: nothing says it is the same one
            return []
        try:
            data = json.loads(self.path.read_text())
        except FileNotFoundError:
            return []
        except (OSError, json.JSONDecodeError) as e:
            log.warning("%s is unreadable (%s): running every rollout again", self.path, e)
            return []
        if {k: data.get(k) for k in self.key} != self.key:
            log.warning("%s holds rollouts of other settings or another policy: running every rollout again, "
                        "and replacing it", self.path)  # fmt: skip
            return []
        return [EpisodeResult(**ep) for ep in data["episodes"]][: self.cfg.episodes]

    def write(self, episodes: list[EpisodeResult]) -> None:
        atomic_write_text(self.path, json.dumps({**self.key, "episodes": [asdict(e) for e in episodes]}, indent=1))


def _policy_identity(spec) -> dict[str, Any] | None:
    """What makes a second evaluation's policy the same: a reference row's name, a checkpoint's path,
    size and modification time; None for a policy object."""
    if not isinstance(spec, str):
        return None
    if spec in (EXPERT, DO_NOTHING):
        return {"name": spec}
    st = Path(spec).stat()
    return {"checkpoint": str(Path(spec).resolve()), "bytes": st.st_size, "mtime_ns": st.st_mtime_ns}


def scenario_robot(
    task: str,
    scenario: Scenario,
    robot: RobotDescription,
    cameras: Sequence[str],
    width: int,
    height: int,
    task_overrides: dict[str, Any] | None = None,
) -> SimRobot:
    """The simulated robot an evaluation runs ``task`` in under ``scenario``: its task changes (with
    ``task_overrides`` on top) and robot appearance, rendering ``cameras`` at ``width`` x ``height``."""
    from panoptes.sim.tasks import get_task

    built = get_task(task, **{**scenario.task_overrides, **(task_overrides or {})})
    config = SimConfig(width=width, height=height, cameras=tuple(cameras), appearance=scenario.appearance)
    return SimRobot(built, config, robot)


def episode_observer(
    env: SimRobot, seed: int, scenario: Scenario, cameras: Sequence[str], T_o: int, blink: str, max_frame_age_s: float
) -> tuple[FaultyFrameSource, ObservationAssembler]:
    """What a policy sees in the episode of ``seed``: the scenario's camera faults for that seed around
    the simulated cameras, assembled at the observation rate. Call it after ``env.reset(seed)``."""
    frames = FaultyFrameSource(env, scenario.faults_for(seed))
    assembler = ObservationAssembler(
        frames, env, cameras, T_o, env.clock, blink_mode=blink, max_frame_age_s=max_frame_age_s
    )
    return frames, assembler


def _policy_label(spec: str | ChunkPolicy | None, cfg: EvalConfig) -> str:
    if cfg.policy_server:
        return f"policy-server {cfg.policy_server}"
    return spec if isinstance(spec, str) else type(spec).__name__


def print_progress(k: int, n: int, ep: EpisodeResult, done: list[EpisodeResult], what: str) -> None:
    running = float(np.mean([e.score for e in done]))
    video = f", video {ep.video_s:.1f} s" if ep.video else ""
    print(f"[{what}] episode {k + 1}/{n} seed {ep.seed}: score {ep.score:.2f}, running mean {running:.3f} "
          f"({ep.seconds:.1f} s{video})", file=sys.stderr, flush=True)  # fmt: skip


def _top_down_view(env: SimRobot, cfg: EvalConfig):
    if not cfg.videos:
        return None
    from panoptes.sim.episode_video import top_down_view

    return top_down_view(env)


def _open_video(env: SimRobot, target):
    path, view, held = target if target is not None else (None, None, None)
    if path is None:
        return None
    from panoptes.sim.episode_video import SimEpisodeVideo

    video = SimEpisodeVideo(env, path, view, title=f"{env.task.name} seed {env.seed}", hold=held is not None)
    if held is not None:
        held.append(video)  # the caller draws or drops it once the episode's score is known
    return video


def _close_video(video) -> tuple[str | None, float]:
    if video is None or video.video.held:
        return None, 0.0
    return str(video.close()), video.seconds


def _policy_episode(
    env: SimRobot, policy, seed: int, cfg: EvalConfig, blink: str, scenario, sheet, video_target=None
) -> EpisodeResult:
    env.reset(seed)
    video = _open_video(env, video_target)
    frames, assembler = episode_observer(env, seed, scenario, policy.camera_names, policy.T_o, blink,
                                         cfg.max_frame_age_s)  # fmt: skip
    runner = ChunkRunner(
        policy, assembler, env, env.clock, env.robot.joint_limits,
        RunnerConfig(control_hz=env.config.control_hz, action_hz=env.config.obs_hz, T_a=cfg.T_a,
                     asynchronous=cfg.asynchronous),
    )  # fmt: skip
    pictures: list[tuple[float, np.ndarray]] = []
    next_picture = [0.0]

    def stop() -> bool:
        if sheet is not None and env.data.time >= next_picture[0]:
            pictures.append((float(env.data.time), env.view(SHEET_CAMERA, cfg.sheet_size)))
            next_picture[0] += cfg.sheet_every_s
        running = env.score().score
        if video is not None and assembler.history:
            video.observe(assembler.history[-1], policy.camera_names, running)
        return running >= COMPLETE

    start = time.perf_counter()
    try:
        stats = runner.run(env.task.episode_seconds, stop=stop)
    finally:
        video_file, video_s = _close_video(video)
    score = env.score()
    _finish_sheet(env, sheet, pictures, score.score, cfg)
    return EpisodeResult(
        seed=seed, score=score.score, success=score.success, seconds=time.perf_counter() - start,
        sheet=str(sheet) if sheet else None, video=video_file, video_s=video_s,
        stats={"chunks": stats.chunks, "ticks": stats.ticks, "skipped_actions": stats.skipped_actions,
               "velocity_limited": stats.velocity_limited, "dropped": frames.stats.dropped,
               "delayed": frames.stats.delayed, "camera_steps": frames.stats.steps,
               "mean_inference_s": float(np.mean(stats.inference_s)) if stats.inference_s else 0.0,
               "prefetches": stats.prefetches},
    )  # fmt: skip


def _expert_episode(env: SimRobot, seed: int, cfg: EvalConfig, sheet, video_target=None) -> EpisodeResult:
    from panoptes.sim.collect import run_expert_episode

    pictures: list[tuple[float, np.ndarray]] = []
    next_picture = [0.0]
    video = [None]

    def on_step(record) -> None:
        if sheet is not None and env.data.time >= next_picture[0]:
            pictures.append((float(env.data.time), env.view(SHEET_CAMERA, cfg.sheet_size)))
            next_picture[0] += cfg.sheet_every_s
        if video_target is not None and video_target[0] is not None:
            if video[0] is None:  # opened after the reset, which sets the seed it is titled with
                video[0] = _open_video(env, video_target)
            video[0].record(record, env.score().score)

    start = time.perf_counter()
    try:
        run_expert_episode(env, seed, record=on_step, episode_id="expert")
    finally:
        video_file, video_s = _close_video(video[0])
    score = env.score()
    _finish_sheet(env, sheet, pictures, score.score, cfg)
    return EpisodeResult(seed=seed, score=score.score, success=score.success, seconds=time.perf_counter() - start,
                         sheet=str(sheet) if sheet else None, video=video_file, video_s=video_s)  # fmt: skip


def _finish_sheet(env: SimRobot, sheet, pictures, score: float, cfg: EvalConfig) -> None:
    if sheet is None:
        return
    pictures.append((float(env.data.time), env.view(SHEET_CAMERA, cfg.sheet_size)))
    write_contact_sheet(sheet, pictures, title=f"{env.task.name} seed {env.seed}: score {score:.2f}")


def write_contact_sheet(
    path: Path, pictures: list[tuple[float, np.ndarray]], title: str = "", columns: int = 8
) -> None:
    """Frames in a grid, each labelled with its time; RGB in, PNG out."""
    import cv2

    tiles = []
    for t, img in pictures:
        tile = np.ascontiguousarray(img.copy())
        cv2.putText(tile, f"{t:.1f}s", (3, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(tile)
    h, w = tiles[0].shape[:2]
    while len(tiles) % columns:
        tiles.append(np.zeros((h, w, 3), np.uint8))
    rows = [np.concatenate(tiles[i : i + columns], axis=1) for i in range(0, len(tiles), columns)]
    grid = np.concatenate(rows, axis=0)
    header = np.full((22, grid.shape[1], 3), 255, np.uint8)
    cv2.putText(header, title, (4, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    image = np.concatenate([header, grid], axis=0)
    if not cv2.imwrite(str(path), np.ascontiguousarray(image[..., ::-1])):
        raise OSError(f"could not write the contact sheet {path}")


def log_to_mlflow(result: dict[str, Any], uri: str, experiment: str, artifacts: Path | None = None) -> str:
    """One MLflow run per evaluation; ``panoptes report`` reads these back. Returns the run id."""
    import mlflow

    from panoptes.training.fit import artifact_location
    from panoptes.training.tracking import open_store, retry_locked

    # the tables and the experiment (artifacts beside the store, not in the cwd) are made once, under
    # open_store's lock; the run then names the experiment by id, so nothing here creates it again
    client = open_store(uri, experiment, artifact_location(uri))
    found = retry_locked(lambda: client.get_experiment_by_name(experiment), f"the MLflow store {uri}")
    mlflow.set_tracking_uri(uri)
    mlflow.set_experiment(experiment_id=found.experiment_id)
    name = f"eval/{result['task']}/{result['scenario']}/{result['variant']}"
    with mlflow.start_run(run_name=name) as run:
        mlflow.set_tags({"panoptes.kind": "eval", "task": result["task"], "scenario": result["scenario"],
                         "variant": result["variant"], **result["config"].get("tags", {})})  # fmt: skip
        cfg = result["config"]
        mlflow.log_params({"policy": result["policy"], "episodes": cfg["episodes"], "seed": cfg["seed"],
                           "blink_mode": result["blink_mode"], "render": f"{cfg['width']}x{cfg['height']}"})  # fmt: skip
        mlflow.log_metrics({"score_mean": result["score_mean"], "score_std": result["score_std"],
                            "success_rate": result["success_rate"]})  # fmt: skip
        for i, ep in enumerate(result["episodes"]):
            mlflow.log_metric("episode_score", ep["score"], step=i)
        if artifacts is not None:
            mlflow.log_artifacts(str(artifacts))
        return run.info.run_id


def result_dir(cfg: EvalConfig, variant: str) -> Path:
    """Where an evaluation's ``result.json`` and contact sheets go."""
    return Path(cfg.out_dir) / f"{cfg.task}_{cfg.scenario}_{_slug(variant)}"


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "-" for c in text)
