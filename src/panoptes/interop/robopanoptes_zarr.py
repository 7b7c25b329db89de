"""Import the RoboPanoptes release's processed datasets (``sweep.zarr.zip`` & co) into panoptes shards.

The source is a diffusion_policy ReplayBuffer in a zarr v2 zip (``docs/formats.md`` §1):
``data/camera{i}_rgb`` (N, H, W, 3) uint8 JPEG XL, **BGR**, already rotated where the mount is upside
down; ``data/joint_pos`` and ``data/action`` (N, 9) servo radians (model = servo - pi);
``data/camera_pos`` (N, 21, 3) and ``data/camera_ori`` (N, 21, 6) from the authors' MuJoCo model, the
orientation flattened **interleaved** ``[R00, R01, R10, R11, R20, R21]``; ``meta/episode_ends``.

Per episode the importer
- recomputes every camera pose with panoptes' forward kinematics and compares it with the stored one
  (position in metres, rotation as the angle between the two frames); above the thresholds the episode
  is refused, with the worst camera and step named;
- resamples from the recording rate (30 Hz in the release) to the observation rate asked for, by
  taking the recorded step nearest each observation tick (images, joints and action of one step stay
  together; nothing is interpolated);
- writes the steps through the one ``ShardWriter`` (atomic episodes, manifest, statistics), images
  converted to RGB. Episodes already in the output are skipped, so an interrupted import resumes.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from panoptes import signals
from panoptes.data.schema import StepRecord
from panoptes.data.writer import ShardWriter
from panoptes.errors import ConfigError
from panoptes.interfaces import Frame
from panoptes.interop.zarr_zip import ZarrFormatError, ZarrZip
from panoptes.policy.release import RELEASE_CAMERAS
from panoptes.robot.description import RobotDescription
from panoptes.robot.kinematics import CameraKinematics, rotation_from_6d

RELEASE_HZ = 30.0  # teleop/run_env.py control_rate (docs/formats.md §1.7)
SERVO_OFFSET = math.pi  # model angle = servo angle - pi (docs/formats.md §1.5)


def release_image_key(i: int) -> str:
    return f"data/camera{i}_rgb"


def interleaved_to_column_major(ori: np.ndarray) -> np.ndarray:
    """(..., 6) ``[R00, R01, R10, R11, R20, R21]`` (the release) -> ``[R00, R10, R20, R01, R11, R21]`` (ours)."""
    return ori[..., [0, 2, 4, 1, 3, 5]]


@dataclass(kw_only=True)
class ImportSettings:
    obs_hz: float = 10.0  # the rate the shards are written at
    source_hz: float = RELEASE_HZ
    max_position_error: float = 0.005  # metres, worst camera, worst step
    max_rotation_error_deg: float = 3.0
    task: str | None = None
    jpeg_quality: int = 95
    decode_threads: int = 2

    def __post_init__(self) -> None:
        if not 0 < self.obs_hz <= self.source_hz:
            raise ConfigError(
                f"obs_hz must be in (0, source_hz={self.source_hz}]: the importer only drops steps, got {self.obs_hz}"
            )
        if self.max_position_error <= 0 or self.max_rotation_error_deg <= 0:
            raise ConfigError("the pose thresholds (--max-position-error, --max-rotation-error) must be positive")


@dataclass(kw_only=True)
class EpisodeResult:
    index: int
    episode_id: str
    status: str  # "imported", "skipped" (already there), "refused"
    source_steps: int
    steps: int = 0
    position_error: float = math.nan  # metres
    rotation_error_deg: float = math.nan
    worst: str = ""
    reason: str = ""


@dataclass(kw_only=True)
class ImportReport:
    source: Path
    out: Path
    source_hz: float
    obs_hz: float
    episodes: list[EpisodeResult] = field(default_factory=list)
    frames_written: int = 0
    seconds: float = 0.0

    @property
    def refused(self) -> list[EpisodeResult]:
        return [e for e in self.episodes if e.status == "refused"]

    def as_dict(self) -> dict[str, Any]:
        return {
            "source": str(self.source),
            "out": str(self.out),
            "source_hz": self.source_hz,
            "obs_hz": self.obs_hz,
            "frames_written": self.frames_written,
            "seconds": round(self.seconds, 3),
            "episodes": [e.__dict__ for e in self.episodes],
        }


def resample_indices(n: int, source_hz: float, obs_hz: float) -> np.ndarray:
    """Indices of the recorded steps nearest each observation tick k / obs_hz, k = 0, 1, ..."""
    duration = (n - 1) / source_hz
    ticks = np.arange(int(math.floor(duration * obs_hz + 1e-9)) + 1) / obs_hz
    return np.minimum(np.rint(ticks * source_hz).astype(np.int64), n - 1)


def pose_disagreement(
    kinematics: CameraKinematics, joints: np.ndarray, pos: np.ndarray, ori: np.ndarray
) -> tuple[float, float, tuple[int, int], tuple[int, int]]:
    """FK of (L, J) model joints vs stored (L, C, 3) positions and (L, C, 6) interleaved orientations.

    Returns the worst position error (m), worst rotation angle (deg) and where each happens (step, camera)."""
    with torch.no_grad():
        m = kinematics.matrices(torch.from_numpy(joints.astype(np.float64))).numpy()  # (L, C, 4, 4)
        stored_R = rotation_from_6d(torch.from_numpy(interleaved_to_column_major(ori))).numpy()  # (L, C, 3, 3)
    dp = np.linalg.norm(m[..., :3, 3] - pos, axis=-1)  # (L, C)
    rel = np.einsum("lcji,lcjk->lcik", m[..., :3, :3], stored_R)  # R_fk^T R_stored
    cos = np.clip((np.trace(rel, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0)
    dr = np.degrees(np.arccos(cos))  # (L, C)
    ip, ir = np.unravel_index(np.argmax(dp), dp.shape), np.unravel_index(np.argmax(dr), dr.shape)
    return float(dp[ip]), float(dr[ir]), (int(ip[0]), int(ip[1])), (int(ir[0]), int(ir[1]))


class ReleaseDataset:
    """The arrays of one release ``.zarr.zip``, checked for presence and shape when opened."""

    def __init__(self, path: str | os.PathLike, robot: RobotDescription) -> None:
        self.store = ZarrZip(path)
        self.path = self.store.path
        J = robot.n_joints
        names = [c.name for c in robot.body_cameras]
        missing = [n for n in RELEASE_CAMERAS if n not in names]
        if missing:
            raise ValueError(f"robot {robot.name!r} lacks the release's cameras {missing}; use robopanoptes")
        self.cameras = list(RELEASE_CAMERAS)
        C = len(self.cameras)
        ends = self.store.array("meta/episode_ends").read()
        if ends.ndim != 1 or ends.size == 0 or np.any(np.diff(ends) <= 0) or ends[0] <= 0:
            raise ZarrFormatError(f"{self.path}: meta/episode_ends must be increasing positive ends, got {ends[:10]}")
        self.ends = ends.astype(np.int64)
        N = int(self.ends[-1])
        self.arrays = {}
        expect = {
            "data/joint_pos": (N, J),
            "data/action": (N, J),
            "data/camera_pos": (N, C, 3),
            "data/camera_ori": (N, C, 6),
        }
        for name, shape in expect.items():
            a = self.store.array(name)
            if a.shape[: len(shape)] != shape or len(a.shape) != len(shape):
                raise ZarrFormatError(f"{self.path}: array {name!r} has shape {a.shape}, expected {shape}")
            self.arrays[name] = a
        self.image_shape: tuple[int, int] | None = None
        for i in range(C):
            a = self.store.array(release_image_key(i))
            if len(a.shape) != 4 or a.shape[0] != N or a.shape[3] != 3 or a.dtype != np.uint8:
                raise ZarrFormatError(
                    f"{self.path}: array {release_image_key(i)!r} is {a.dtype} {a.shape}, expected uint8 ({N}, H, W, 3)"
                )
            self.image_shape = self.image_shape or a.shape[1:3]
            self.arrays[release_image_key(i)] = a

    @property
    def n_episodes(self) -> int:
        return len(self.ends)

    def bounds(self, k: int) -> tuple[int, int]:
        return (int(self.ends[k - 1]) if k else 0), int(self.ends[k])

    def read(self, name: str, k: int) -> np.ndarray:
        """Episode ``k`` of array ``name``; errors name the episode and its steps."""
        s, e = self.bounds(k)
        try:
            return self.arrays[name].read(s, e)
        except ZarrFormatError as err:
            raise ZarrFormatError(f"episode {k} (steps {s}..{e - 1}): {err}") from err

    def close(self) -> None:
        self.store.close()


def import_release_dataset(
    source: str | os.PathLike,
    out: str | os.PathLike,
    robot: RobotDescription,
    settings: ImportSettings | None = None,
    *,
    progress: Callable[[int], None] | None = None,
    log: Callable[[str], None] = print,
) -> ImportReport:
    """Import every episode of ``source`` into ``out``; returns what happened to each one.

    ``progress(n)`` is called with the number of frames just written (for a progress bar)."""
    settings = settings or ImportSettings()
    ds = ReleaseDataset(source, robot)
    report = ImportReport(source=ds.path, out=Path(out), source_hz=settings.source_hz, obs_hz=settings.obs_hz)
    stem = ds.path.name.split(".")[0] or "release"
    prefix = "".join(ch if ch.isalnum() else "-" for ch in stem)
    writer = ShardWriter(
        out,
        robot=robot,
        cameras=ds.cameras,
        obs_hz=settings.obs_hz,
        control_hz=settings.source_hz,
        source=f"robopanoptes-release:{ds.path.name}",
        task=settings.task or stem,
        image_size=tuple(ds.image_shape) if ds.image_shape else None,
        jpeg_quality=settings.jpeg_quality,
    )
    done = {e.id for e in writer.entries}
    kinematics = CameraKinematics(robot, ds.cameras).double()
    start = time.perf_counter()
    log(
        f"{ds.path}: {ds.n_episodes} episodes, {int(ds.ends[-1])} steps recorded at {settings.source_hz:g} Hz; "
        f"writing {settings.obs_hz:g} Hz observations to {out}"
    )
    pool = ThreadPoolExecutor(max_workers=max(1, settings.decode_threads))
    try:
        for k in range(ds.n_episodes):
            s, e = ds.bounds(k)
            result = EpisodeResult(index=k, episode_id=f"{prefix}-{k:06d}", status="imported", source_steps=e - s)
            report.episodes.append(result)
            if result.episode_id in done:
                result.status = "skipped"
                if progress:
                    progress(len(resample_indices(e - s, settings.source_hz, settings.obs_hz)))
                log(f"episode {k} ({result.episode_id}): already imported, skipped")
                continue
            _import_episode(ds, k, writer, kinematics, settings, result, pool, progress)
            report.frames_written += result.steps
            if result.status == "refused":
                log(f"episode {k} ({result.episode_id}) refused: {result.reason}")
            else:
                log(f"episode {k} ({result.episode_id}): imported, {result.source_steps} -> {result.steps} steps")
    except signals.Interrupted as e:
        new = [r.episode_id for r in report.episodes if r.status == "imported" and r.steps]
        e.kept = [f"{len(new)} episode(s) imported into {out} now ({', '.join(new[-3:]) or 'none'}"
                  f"{', ...' if len(new) > 3 else ''}), {len(done)} there before"]  # fmt: skip
        e.resume = f"panoptes data import robopanoptes-zarr {ds.path} --out {out} (the same options)"
        raise
    finally:
        pool.shutdown()
        ds.close()
    report.seconds = time.perf_counter() - start
    return report


def _import_episode(
    ds: ReleaseDataset,
    k: int,
    writer: ShardWriter,
    kinematics: CameraKinematics,
    settings: ImportSettings,
    result: EpisodeResult,
    pool: ThreadPoolExecutor,
    progress: Callable[[int], None] | None,
) -> None:
    servo = ds.read("data/joint_pos", k)
    leader = ds.read("data/action", k)
    for name, x in (("data/joint_pos", servo), ("data/action", leader)):
        if not np.isfinite(x).all():
            raise ZarrFormatError(f"{ds.path}: episode {k}: array {name!r} holds NaN or inf")
    joints, action = servo - SERVO_OFFSET, leader - SERVO_OFFSET
    pos, ori = ds.read("data/camera_pos", k), ds.read("data/camera_ori", k)
    dp, dr, wp, wr = pose_disagreement(kinematics, joints, pos, ori)
    result.position_error, result.rotation_error_deg = dp, dr
    result.worst = (
        f"position {dp * 1000:.3g} mm at step {wp[0]} camera {ds.cameras[wp[1]]}; "
        f"rotation {dr:.3g} deg at step {wr[0]} camera {ds.cameras[wr[1]]}"
    )
    if dp > settings.max_position_error or dr > settings.max_rotation_error_deg:
        result.status = "refused"
        result.reason = (
            f"the stored camera poses disagree with panoptes' forward kinematics of the stored joints "
            f"({result.worst}; thresholds {settings.max_position_error * 1000:g} mm, "
            f"{settings.max_rotation_error_deg:g} deg): the joints are not in the units or order this "
            "importer expects, or the data came from another robot model. Raise --max-position-error / "
            "--max-rotation-error only if you know why they differ"
        )
        return
    rows = resample_indices(len(joints), settings.source_hz, settings.obs_hz)
    info = {
        "source": str(ds.path),
        "source_episode": k,
        "source_steps": int(len(joints)),
        "source_hz": settings.source_hz,
        "pose_error_m": dp,
        "rotation_error_deg": dr,
    }
    s, _ = ds.bounds(k)
    with writer.episode(result.episode_id) as episode:
        for i, r in enumerate(rows):
            images = list(pool.map(_image, [(ds, k, s, c, int(r)) for c in range(len(ds.cameras))]))
            t = float(r) / settings.source_hz
            frames = tuple(
                Frame(camera=name, timestamp=t, image=img, valid=True, seq=int(r))
                for name, img in zip(ds.cameras, images)
            )
            episode.add(
                StepRecord(
                    episode_id=result.episode_id,
                    index=i,
                    timestamp=t,
                    frames=frames,
                    joints=joints[r],
                    action=action[r],
                )
            )
            if progress:
                progress(1)
        episode.commit(info=info)
    result.steps = len(rows)


def _image(job: tuple[ReleaseDataset, int, int, int, int]) -> np.ndarray:
    ds, k, start, c, row = job
    name = release_image_key(c)
    try:
        bgr = ds.arrays[name].read(start + row, start + row + 1)[0]
    except ZarrFormatError as err:
        raise ZarrFormatError(f"episode {k} step {row}: {err}") from err
    return np.ascontiguousarray(bgr[..., ::-1])  # the release stored OpenCV's BGR (docs/formats.md §1.4)
