"""The README's still frame and the video-cost measurement, as commands:

    python -m panoptes.lab.video_tools still docs/mosaic.png
    python -m panoptes.lab.video_tools cost [EPISODES]

Apart from ``panoptes.sim.episode_video`` because they run whole evaluations (``sim.evaluate``), which
itself draws its videos through ``episode_video``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from panoptes.data.schema import StepRecord
from panoptes.sim.env import SimRobot
from panoptes.sim.episode_video import top_down_view
from panoptes.viz.episode import EpisodeVideo
from panoptes.viz.mosaic import MosaicFrame


def expert_still(out: str | Path, *, task: str = "sweep-easy", seed: int = 3, at_s: float = 6.0, size: int = 96,
                 dropout_p: float = 0.1) -> Path:  # fmt: skip
    """The README's still: the mosaic of a scripted-expert episode at ``at_s`` seconds, with every body
    camera rendered and camera dropout injected by the runtime's fault injector (so masks show)."""
    import cv2

    from panoptes.runtime.faults import FaultConfig, FaultyFrameSource
    from panoptes.sim.backend import default_gl
    from panoptes.sim.collect import run_expert_episode
    from panoptes.sim.env import SimConfig
    from panoptes.sim.tasks import get_task

    default_gl()
    env = SimRobot(get_task(task), SimConfig(width=size, height=size))
    cams = [c.name for c in env.robot.body_cameras]
    view = top_down_view(env)
    faulty = FaultyFrameSource(env, FaultConfig(dropout_p=dropout_p, seed=seed))
    video = EpisodeVideo(Path(out).with_suffix(".mp4"), env.robot, fps=env.config.obs_hz,
                         duration_s=env.task.episode_seconds, background=False)  # fmt: skip
    still: list[np.ndarray] = []

    def on_step(record: StepRecord) -> None:
        frames = {f.camera: f for f in faulty.latest_frames()}
        video.add(
            MosaicFrame(
                time=record.timestamp, cameras=cams, images=np.stack([frames[c].image for c in cams]),
                masked=np.array([not frames[c].valid for c in cams]), joints=record.joints, target=record.action,
                top_down=view.render(), score=env.score().score, title=f"{task} seed {seed} (expert, camera dropout)",
            )
        )  # fmt: skip
        if not still and record.timestamp >= at_s:
            still.append(video.last.copy())

    try:
        run_expert_episode(env, seed, record=on_step, episode_id="still")
    finally:
        video.close()
        view.close()
        env.close()
    image = still[0] if still else video.last
    if not cv2.imwrite(str(out), np.ascontiguousarray(image[..., ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise OSError(f"could not write {out}")
    return Path(out)


def video_cost(*, task: str = "sweep-easy", episodes: int = 2, size: int = 96, out: str = "outputs/video-cost") -> dict:
    """What the videos add to ``sim eval``: the same episodes (a hold-still policy on every body camera,
    the cheapest policy, so the fraction is an upper bound) with videos off and on, interleaved so a
    change in machine load hits both. -> per-episode wall seconds and the fraction the video adds."""
    import os

    from panoptes.robot.registry import get_robot
    from panoptes.runtime.runner import HoldPolicy
    from panoptes.sim.evaluate import EvalConfig, evaluate

    cams = [c.name for c in get_robot("robopanoptes").body_cameras]
    seconds: dict[bool, list[float]] = {False: [], True: []}
    video_s: list[float] = []
    for k in range(episodes):
        for videos in (False, True):
            cfg = EvalConfig(task=task, episodes=1, seed=100_000 + k, width=size, height=size, out_dir=out,
                             videos=videos, progress=False, variant=f"hold-videos-{'on' if videos else 'off'}")  # fmt: skip
            ep = evaluate(HoldPolicy(camera_names=cams), cfg)["episodes"][0]
            seconds[videos].append(ep["seconds"])
            if videos:
                video_s.append(ep["video_s"])
    off, on = float(np.mean(seconds[False])), float(np.mean(seconds[True]))
    return {"task": task, "episodes": episodes, "episode_s_videos_off": seconds[False],
            "episode_s_videos_on": seconds[True], "added_s_per_episode": on - off, "added_fraction": (on - off) / off,
            "video_work_s_per_episode": float(np.mean(video_s)), "loadavg": os.getloadavg()}  # fmt: skip


if __name__ == "__main__":  # python -m panoptes.lab.video_tools still docs/mosaic.png | cost
    import json
    import sys

    if sys.argv[1:2] == ["cost"]:
        print(json.dumps(video_cost(episodes=int(sys.argv[2]) if len(sys.argv) > 2 else 2), indent=1))
    elif sys.argv[1:2] == ["still"]:
        print(expert_still(sys.argv[2] if len(sys.argv) > 2 else "mosaic.png"))
    else:
        raise SystemExit("usage: python -m panoptes.lab.video_tools still OUT.png | cost [EPISODES]")
