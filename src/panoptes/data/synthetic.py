"""A generated demonstration dataset, written through the one ShardWriter.

Joint trajectories are smooth (a few low-frequency sinusoids per joint, inside the joint limits); the
action at step t is the joint configuration of step t + 1 (the leader leads the follower by one step).
Every camera's image is a colour gradient whose phase follows the joints, so a policy can learn the
joints from the images: red shifts with joint ``c % J`` across the image, green with joint
``(c + 1) % J`` down the image, blue with the camera index and the sum of the joints.

Used by the tests everywhere and by the first ``make demo``.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from panoptes.data.schema import StepRecord
from panoptes.data.writer import ShardWriter, read_manifest
from panoptes.interfaces import Frame
from panoptes.robot.description import RobotDescription

_N_WAVES = 3  # sinusoids per joint
_AMPLITUDE = 0.6  # fraction of each joint's half-range the trajectory may use


def joint_trajectory(robot: RobotDescription, n: int, rng: np.random.Generator, obs_hz: float) -> np.ndarray:
    """(n, J) smooth joint angles inside the limits: per joint, a sum of sinusoids of 0.03-0.3 Hz."""
    limits = robot.joint_limits  # (J, 2)
    centre, half = limits.mean(1), (limits[:, 1] - limits[:, 0]) / 2
    t = np.arange(n)[:, None, None] / obs_hz  # (n, 1, 1) seconds
    freq = rng.uniform(0.03, 0.3, size=(1, robot.n_joints, _N_WAVES))
    phase = rng.uniform(0, 2 * np.pi, size=(1, robot.n_joints, _N_WAVES))
    weight = rng.dirichlet(np.ones(_N_WAVES), size=robot.n_joints)[None]  # sums to 1 per joint
    wave = (weight * np.sin(2 * np.pi * freq * t + phase)).sum(-1)  # (n, J) in [-1, 1]
    return centre + _AMPLITUDE * half * wave


def gradient_images(
    joints: np.ndarray, robot: RobotDescription, camera_indices: Sequence[int], hw: tuple[int, int]
) -> np.ndarray:
    """(J,) joints -> (N_cam, H, W, 3) uint8 RGB gradients whose phase follows the joints."""
    h, w = hw
    q = (joints - robot.joint_limits.mean(1)) / (np.diff(robot.joint_limits, axis=1)[:, 0] / 2)  # (J,) in [-1, 1]
    c = np.asarray(camera_indices)
    a = q[c % len(q)][:, None, None]  # (N, 1, 1)
    b = q[(c + 1) % len(q)][:, None, None]
    u = np.linspace(0, 1, w)[None, None, :]  # (1, 1, W)
    v = np.linspace(0, 1, h)[None, :, None]  # (1, H, 1)
    red = 0.5 + 0.5 * np.cos(np.pi * (u - a))  # (N, 1, W)
    green = 0.5 + 0.5 * np.cos(np.pi * (v - b))  # (N, H, 1)
    blue = 0.5 + 0.5 * np.sin(c[:, None, None] + q.sum())  # (N, 1, 1)
    img = np.stack(np.broadcast_arrays(red, green, blue), axis=-1)  # (N, H, W, 3)
    return (img * 255).round().astype(np.uint8)


def write_synthetic_dataset(
    root: str | os.PathLike,
    robot: RobotDescription,
    n_episodes: int,
    steps: int | Sequence[int],
    image_size: int | tuple[int, int],
    cameras: Sequence[str] | None = None,
    seed: int = 0,
    *,
    obs_hz: float = 10.0,
    val_every: int = 10,
    dropout: float = 0.0,
    jpeg_quality: int = 90,
) -> dict[str, Any]:
    """Write ``n_episodes`` generated episodes to ``root`` and return the manifest.

    ``steps`` is one length for every episode or one length per episode. ``image_size`` is a side
    (square) or ``(H, W)``. ``cameras`` defaults to every camera of the robot. ``dropout`` marks that
    fraction of frames invalid (black image, ``valid=False``), like a failing camera. Every
    ``val_every``-th episode goes to the val split (the writer's rule). Appends when ``root`` already
    holds a dataset of the same robot and cameras.
    """
    lengths = [int(steps)] * n_episodes if isinstance(steps, int | np.integer) else [int(s) for s in steps]
    if len(lengths) != n_episodes or min(lengths, default=1) < 1:
        raise ValueError(f"steps must be a positive length or {n_episodes} positive lengths, got {steps!r}")
    hw = (int(image_size), int(image_size)) if isinstance(image_size, int | np.integer) else tuple(map(int, image_size))
    if len(hw) != 2 or min(hw) < 1:
        raise ValueError(f"image_size must be a side or (H, W), got {image_size!r}")
    if not 0 <= dropout < 1:
        raise ValueError(f"dropout must be in [0, 1), got {dropout}")
    names = list(cameras) if cameras is not None else robot.camera_names
    camera_indices = [robot.camera_names.index(robot.camera(n).name) for n in names]
    rng = np.random.default_rng(seed)
    writer = ShardWriter(
        root,
        robot=robot,
        cameras=names,
        obs_hz=obs_hz,
        source="synthetic",
        task="synthetic",
        jpeg_quality=jpeg_quality,
        val_every=val_every,
    )
    for length in lengths:
        q = joint_trajectory(robot, length + 1, rng, obs_hz)  # (L + 1, J): one extra for the last action
        with writer.episode() as episode:
            for i in range(length):
                images = gradient_images(q[i], robot, camera_indices, hw)  # (N, H, W, 3)
                valid = rng.random(len(names)) >= dropout
                images[~valid] = 0
                frames = tuple(
                    Frame(camera=n, timestamp=i / obs_hz, image=images[k], valid=bool(valid[k]), seq=i)
                    for k, n in enumerate(names)
                )
                episode.add(
                    StepRecord(
                        episode_id=episode.episode_id,
                        index=i,
                        timestamp=i / obs_hz,
                        frames=frames,
                        joints=q[i],
                        action=q[i + 1],
                    )
                )
            episode.commit(info={"generator": "synthetic", "seed": seed})
    return read_manifest(Path(root))
