"""Reading demonstration shards: decoded steps, corruption errors, and dataset validation.

One shard holds one episode (``panoptes.data.writer``). ``iter_step_chunks`` streams a shard's samples
in order, parses each ``meta.json`` and decodes the JPEGs of the requested cameras with OpenCV
(BGR -> RGB on the way out), ``decode_batch`` steps at a time. Decoding happens wherever the iterator
runs, i.e. inside the DataLoader workers, and only the windows' batches cross the process boundary.

Corruption (a sample that does not parse or decode, a truncated or short shard) raises
``CorruptSampleError`` / ``CorruptShardError`` naming the shard file and the sample key. With
``skip_corrupt=True`` it is reported in the chunk instead (``meta_ok``/``images_ok`` False and the
error attached), so the caller can drop what depended on it and count it; nothing is made up.

``validate_dataset(root)`` checks every shard against the manifest and its sidecar and returns a
report (the simulator's tests call it on collected shards).
"""

from __future__ import annotations

import json
import math
import os
import tarfile
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from panoptes.data.schema import META_FIELD, image_field, sample_key
from panoptes.data.writer import MANIFEST, build_manifest, read_manifest
from panoptes.errors import UserError
from panoptes.robot.description import RobotDescription

_FIX = (
    "re-record the episode, or delete its shard and sidecar ({sidecar}) and let the writer rebuild the "
    "manifest, or set data.skip_corrupt=true to skip and count such samples"
)


def _cv2():
    try:
        import cv2
    except ImportError as e:  # pragma: no cover - a declared dependency
        raise ImportError("reading shards needs OpenCV: pip install opencv-python-headless") from e
    return cv2


class CorruptDataError(UserError, RuntimeError):
    """A shard or sample that cannot be read. ``path`` is the shard, ``key`` the sample key (or the
    last good key before a truncation, or None)."""

    def __init__(self, path: Path, key: str | None, reason: str) -> None:
        self.path, self.key, self.reason = Path(path), key, reason
        sidecar = self.path.with_suffix(".json").name
        UserError.__init__(self, f"{self.path}: {self.where}: {reason}; " + _FIX.format(sidecar=sidecar))

    @property
    def where(self) -> str:
        return f"sample {self.key!r}"


class CorruptSampleError(CorruptDataError):
    """One sample is unreadable (bad meta.json, missing field, undecodable or mis-sized JPEG)."""


class CorruptShardError(CorruptDataError):
    """The shard is unreadable from ``first_missing`` on (truncated, short, out of order)."""

    def __init__(self, path: Path, key: str | None, reason: str, first_missing: int) -> None:
        self.first_missing = first_missing
        super().__init__(path, key, reason)

    @property
    def where(self) -> str:
        return f"after sample {self.key!r}" if self.key else "at the first sample"


@dataclass(frozen=True, kw_only=True)
class EpisodeSource:
    """Where one episode lives and what its samples hold (from the manifest)."""

    path: Path  # the shard
    episode_id: str
    length: int
    split: str
    recorded_cameras: tuple[str, ...]  # manifest order: the order of cam_valid in meta.json
    n_joints: int


def episode_sources(root: str | os.PathLike, manifest: dict[str, Any] | None = None) -> list[EpisodeSource]:
    """Every episode of a dataset, in manifest order."""
    root = Path(root)
    manifest = read_manifest(root) if manifest is None else manifest
    cams, n_joints = tuple(manifest["cameras"]), len(manifest["joint_names"])
    return [
        EpisodeSource(
            path=root / e["shard"],
            episode_id=e["id"],
            length=int(e["length"]),
            split=e["split"],
            recorded_cameras=cams,
            n_joints=n_joints,
        )
        for e in manifest["episodes"]
    ]


@dataclass(kw_only=True)
class StepChunk:
    """Up to ``decode_batch`` consecutive steps of one shard. ``images[i]`` is (N_cam, H, W, 3) RGB uint8
    for the steps that were to be decoded (None otherwise or when unusable)."""

    indices: np.ndarray  # (n,) int64 step indices
    keys: list[str]
    joints: np.ndarray  # (n, J) float32
    action: np.ndarray  # (n, J) float32
    camera_valid: np.ndarray  # (n, N_cam) bool, requested cameras in the requested order
    timestamp: np.ndarray  # (n,) float64
    meta_ok: np.ndarray  # (n,) bool: joints/action/valid flags are usable
    images_ok: np.ndarray  # (n,) bool: images decoded (True where no decoding was asked)
    images: list[np.ndarray | None]
    errors: list[CorruptDataError | None]

    def __len__(self) -> int:
        return len(self.keys)


@dataclass(slots=True)
class _Raw:
    index: int
    key: str
    meta: dict[str, Any] | None
    jpegs: dict[str, bytes]
    error: CorruptDataError | None = None
    fields: tuple[str, ...] = ()


def _parse_sample(src: EpisodeSource, index: int, key: str, fields: dict[str, bytes], cameras: Sequence[str]) -> _Raw:
    raw = _Raw(index=index, key=key, meta=None, jpegs={}, fields=tuple(sorted(fields)))
    try:
        if META_FIELD not in fields:
            raise ValueError(f"no {META_FIELD} field (fields: {sorted(fields)})")
        meta = json.loads(fields[META_FIELD])
        if meta.get("index") != index or meta.get("episode") != src.episode_id:
            raise ValueError(
                f"meta names step {meta.get('episode')!r}/{meta.get('index')!r}, expected {src.episode_id!r}/{index}"
            )
        for name, n in (("joints", src.n_joints), ("action", src.n_joints), ("cam_valid", len(src.recorded_cameras))):
            if not isinstance(meta.get(name), list) or len(meta[name]) != n:
                raise ValueError(f"meta {name!r} must hold {n} values, got {meta.get(name)!r}")
        if not (np.isfinite(meta["joints"]).all() and np.isfinite(meta["action"]).all()):
            raise ValueError("joints or action hold NaN/inf")
        raw.meta = meta
        missing = [c for c in cameras if image_field(c) not in fields]
        if missing:
            raise ValueError(f"no image for camera(s) {missing} (fields: {sorted(fields)})")
        raw.jpegs = {c: fields[image_field(c)] for c in cameras}
    except (ValueError, TypeError, UnicodeDecodeError) as e:  # json.JSONDecodeError is a ValueError
        raw.error = CorruptSampleError(src.path, key, str(e))
    return raw


def _iter_samples(src: EpisodeSource, select: Callable[[str], bool] | None) -> Iterator[tuple[str, dict[str, bytes]]]:
    """(key, {field: bytes}) per sample, in tar order (webdataset's tar iterator, grouped by key)."""
    from webdataset.tariterators import base_plus_ext, tar_file_iterator

    with open(src.path, "rb") as f:
        key, fields = None, {}
        for member in tar_file_iterator(f, select_files=select):
            k, suffix = base_plus_ext(member["fname"])
            if k is None:
                continue
            if k != key:
                if key is not None:
                    yield key, fields
                key, fields = k, {}
            fields[suffix] = member["data"]
        if key is not None:
            yield key, fields


def has_end_marker(path: Path) -> bool:
    """Whether a tar ends with its end-of-archive blocks. tarfile's stream reader ends silently when a
    file is cut at a member boundary; a whole archive ends in two zero blocks, which no member's data
    (JPEG, JSON) can end with."""
    size = path.stat().st_size
    if size < 1024 or size % 512:
        return False
    with open(path, "rb") as f:
        f.seek(size - 1024)
        return f.read(1024) == bytes(1024)


def _iter_raw(
    src: EpisodeSource, cameras: Sequence[str], stop: int, skip_corrupt: bool, all_fields: bool = False
) -> Iterator[_Raw]:
    """Parsed samples 0 .. stop-1. A sample is yielded once the next one has begun (or the archive
    ended whole), so a sample cut off by a truncation is reported as the shard's loss, not as a bad
    sample."""
    wanted = {META_FIELD, *(image_field(c) for c in (src.recorded_cameras if all_fields else cameras))}

    def select(fname: str) -> bool:
        return fname.split(".", 1)[-1] in wanted

    index, last_key = 0, None
    pending: tuple[int, str, dict[str, bytes]] | None = None
    try:
        for key, fields in _iter_samples(src, None if all_fields else select):
            if pending is not None:  # a new sample has begun: the pending one is whole
                yield _parse_sample(src, *pending, cameras)
                last_key, pending = pending[1], None
            if index >= stop:
                return
            expected = sample_key(src.episode_id, index)
            if key != expected:
                raise CorruptShardError(src.path, last_key, f"found sample {key!r} where {expected!r} belongs", index)
            pending, index = (index, key, fields), index + 1
        if pending is not None:
            if not wanted <= set(pending[2]) and not has_end_marker(src.path):
                raise CorruptShardError(
                    src.path, last_key, "truncated inside the next sample (no end-of-archive marker)", pending[0]
                )
            yield _parse_sample(src, *pending, cameras)
            last_key, pending = pending[1], None
        if index < stop:
            reason = f"holds {index} samples, the manifest says {src.length}"
            if not has_end_marker(src.path):
                reason += " (truncated: no end-of-archive marker)"
            raise CorruptShardError(src.path, last_key, reason, index)
    except (tarfile.TarError, OSError, EOFError, CorruptShardError) as e:
        first_missing = pending[0] if pending is not None else index  # a sample cut short is lost too
        if not isinstance(e, CorruptShardError):
            reason = f"unreadable tar ({type(e).__name__}: {str(e).split(' @ ')[0]})"
            e = CorruptShardError(src.path, last_key, reason, first_missing)
        if not skip_corrupt:
            raise e from None
        for i in range(e.first_missing, stop):  # everything from here on is lost: say so, step by step
            yield _Raw(index=i, key=sample_key(src.episode_id, i), meta=None, jpegs={}, error=e)


def decode_jpeg(data: bytes) -> np.ndarray | None:
    """JPEG bytes -> RGB uint8 (H, W, 3); None when undecodable."""
    cv2 = _cv2()
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    return None if bgr is None else cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _decode_step(src: EpisodeSource, raw: _Raw, cameras: Sequence[str], hw: tuple[int, int] | None) -> np.ndarray:
    """(N_cam, H, W, 3) for one step; raises CorruptSampleError naming the camera. Each JPEG is
    decoded once and converted to RGB straight into its slot of the step's array (no extra copy)."""
    cv2 = _cv2()
    out: np.ndarray | None = None
    for c, name in enumerate(cameras):
        bgr = cv2.imdecode(np.frombuffer(raw.jpegs[name], np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise CorruptSampleError(src.path, raw.key, f"camera {name!r}: JPEG does not decode")
        want = hw if out is None else out.shape[1:3]
        if want is not None and bgr.shape[:2] != tuple(want):
            raise CorruptSampleError(
                src.path,
                raw.key,
                f"camera {name!r} is {bgr.shape[0]}x{bgr.shape[1]}, the other images are {want[0]}x{want[1]} (batches need one size)",
            )
        if out is None:
            out = np.empty((len(cameras), *bgr.shape), np.uint8)  # (N_cam, H, W, 3)
        cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB, dst=out[c])
    assert out is not None
    return out


def iter_step_chunks(
    src: EpisodeSource,
    cameras: Sequence[str],
    *,
    decode: Callable[[int], bool] | None = None,
    stop: int | None = None,
    decode_batch: int = 8,
    skip_corrupt: bool = False,
    image_hw: tuple[int, int] | None = None,
) -> Iterator[StepChunk]:
    """Stream steps ``0 .. stop-1`` of one episode in chunks of ``decode_batch``.

    ``decode(index)`` says which steps' images to decode (default: all); the others only have their
    meta parsed (the tar is read through regardless; reading is cheap next to decoding).
    ``image_hw`` enforces one image size. ``cameras`` must be recorded cameras; the camera_valid
    columns follow their order.
    """
    for c in cameras:
        if c not in src.recorded_cameras:
            raise KeyError(f"{src.path}: camera {c!r} was not recorded; recorded: {list(src.recorded_cameras)}")
    col = np.array([src.recorded_cameras.index(c) for c in cameras], dtype=np.int64)
    stop = src.length if stop is None else min(stop, src.length)
    hw = image_hw
    batch: list[_Raw] = []
    for raw in _iter_raw(src, cameras, stop, skip_corrupt):
        batch.append(raw)
        if len(batch) >= decode_batch:
            chunk, hw = _make_chunk(src, batch, cameras, col, decode, skip_corrupt, hw)
            yield chunk
            batch = []
    if batch:
        yield _make_chunk(src, batch, cameras, col, decode, skip_corrupt, hw)[0]


def _make_chunk(
    src: EpisodeSource,
    batch: list[_Raw],
    cameras: Sequence[str],
    col: np.ndarray,
    decode: Callable[[int], bool] | None,
    skip_corrupt: bool,
    hw: tuple[int, int] | None,
) -> tuple[StepChunk, tuple[int, int] | None]:
    """Decode one chunk; returns it and the image size seen (the first decoded image fixes it)."""
    n, J = len(batch), src.n_joints
    chunk = StepChunk(
        indices=np.array([r.index for r in batch], np.int64),
        keys=[r.key for r in batch],
        joints=np.zeros((n, J), np.float32),
        action=np.zeros((n, J), np.float32),
        camera_valid=np.zeros((n, len(cameras)), bool),
        timestamp=np.zeros(n),
        meta_ok=np.zeros(n, bool),
        images_ok=np.ones(n, bool),
        images=[None] * n,
        errors=[None] * n,
    )
    for i, raw in enumerate(batch):
        if raw.meta is not None:
            chunk.meta_ok[i] = True
            chunk.joints[i], chunk.action[i] = raw.meta["joints"], raw.meta["action"]
            chunk.camera_valid[i] = np.asarray(raw.meta["cam_valid"], bool)[col]
            chunk.timestamp[i] = float(raw.meta.get("timestamp", math.nan))
        error = raw.error
        if error is None and (decode is None or decode(raw.index)):
            try:
                chunk.images[i] = _decode_step(src, raw, cameras, hw)
                hw = hw or tuple(chunk.images[i].shape[1:3])
            except CorruptSampleError as e:
                error = e
        if error is not None:
            if not skip_corrupt:
                raise error
            chunk.errors[i] = error  # meta_ok stays True when only an image is bad
            chunk.images_ok[i] = False
    return chunk, hw


# ---- validation -------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class Problem:
    file: str
    key: str | None
    message: str

    def __str__(self) -> str:
        return f"{self.file}" + (f" [{self.key}]" if self.key else "") + f": {self.message}"


@dataclass(kw_only=True)
class DatasetReport:
    """What ``validate_dataset`` found. ``ok`` is True when there are no problems."""

    root: Path
    n_episodes: int = 0
    n_steps: int = 0
    cameras: list[str] = field(default_factory=list)
    image_shapes: dict[str, list[tuple[int, int]]] = field(default_factory=dict)  # camera -> distinct (H, W)
    problems: list[Problem] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def add(self, file: str | Path, key: str | None, message: str) -> None:
        self.problems.append(Problem(file=str(file), key=key, message=message))

    def summary(self, limit: int = 20) -> str:
        head = f"{self.root}: {self.n_episodes} episodes, {self.n_steps} steps, {len(self.problems)} problem(s)"
        lines = [str(p) for p in self.problems[:limit]]
        if len(self.problems) > limit:
            lines.append(f"... and {len(self.problems) - limit} more")
        return "\n  ".join([head, *lines])

    def raise_for_problems(self) -> None:
        if self.problems:
            raise ValueError(self.summary())


def validate_dataset(
    root: str | os.PathLike, robot: RobotDescription | None = None, *, decode: bool = True
) -> DatasetReport:
    """Check every shard against the manifest and the sidecars: sample count and keys, fields (one JPEG
    per manifest camera + meta.json), meta lengths, joints equal to the sidecar's, per-episode min/max,
    image decodability and sizes (``decode=False`` skips decoding), stray shards. With ``robot``, also
    the description id. Raises only when ``root`` is not a dataset; everything else is reported."""
    root = Path(root)
    manifest = read_manifest(root)
    report = DatasetReport(
        root=root,
        cameras=list(manifest["cameras"]),
        n_episodes=len(manifest["episodes"]),
        n_steps=sum(int(e["length"]) for e in manifest["episodes"]),
    )
    mpath = root / MANIFEST
    if robot is not None and manifest.get("description_id") != robot.description_id:
        report.add(
            mpath,
            None,
            f"description_id {manifest.get('description_id')!r} is not the robot's {robot.description_id!r}",
        )
    if manifest.get("n_episodes") != report.n_episodes or manifest.get("n_steps") != report.n_steps:
        report.add(
            mpath,
            None,
            f"n_episodes/n_steps {manifest.get('n_episodes')}/{manifest.get('n_steps')} disagree with the episode list ({report.n_episodes}/{report.n_steps})",
        )
    if manifest.get("stats") != build_manifest({}, _entries(manifest))["stats"]:
        report.add(mpath, None, "stats disagree with the episodes' min/max")
    listed = {e["shard"] for e in manifest["episodes"]}
    for stray in sorted(p.name for p in root.glob("*.tar") if p.name not in listed):
        report.add(
            root / stray, None, "shard not in the manifest (no sidecar? re-open the writer to rebuild the manifest)"
        )
    shapes: dict[str, set[tuple[int, int]]] = {c: set() for c in report.cameras}
    for entry, src in zip(manifest["episodes"], episode_sources(root, manifest)):
        _validate_episode(root, entry, src, report, shapes, decode)
    report.image_shapes = {c: sorted(s) for c, s in shapes.items()}
    distinct = {s for ss in shapes.values() for s in ss}
    if len(distinct) > 1:
        report.add(root, None, f"images come in several sizes {sorted(distinct)}; batches need one size")
    return report


def _entries(manifest: dict[str, Any]) -> list[Any]:
    from panoptes.data.writer import EpisodeEntry

    return [EpisodeEntry(**e) for e in manifest["episodes"]]


def _validate_episode(
    root: Path,
    entry: dict[str, Any],
    src: EpisodeSource,
    report: DatasetReport,
    shapes: dict[str, set[tuple[int, int]]],
    decode: bool,
) -> None:
    sidecar_path = root / f"{src.episode_id}.json"
    if not src.path.exists():
        report.add(src.path, None, "shard listed in the manifest does not exist")
        return
    sidecar_joints = None
    try:
        sidecar = json.loads(sidecar_path.read_text())
        if sidecar.get("entry") != entry:
            report.add(sidecar_path, None, "sidecar entry differs from the manifest's")
        sidecar_joints = np.asarray(sidecar["joints"], dtype=np.float64)
        if sidecar_joints.shape != (src.length, src.n_joints):
            report.add(
                sidecar_path, None, f"joints have shape {sidecar_joints.shape}, expected {(src.length, src.n_joints)}"
            )
            sidecar_joints = None
    except (OSError, ValueError, KeyError) as e:
        report.add(sidecar_path, None, f"sidecar unreadable: {e}")
    expected_fields = {META_FIELD, *(image_field(c) for c in src.recorded_cameras)}
    joints, actions = [], []
    for raw in _iter_raw(src, src.recorded_cameras, src.length, skip_corrupt=True, all_fields=True):
        if isinstance(raw.error, CorruptShardError):
            report.add(src.path, raw.error.key, raw.error.reason)
            return
        if raw.error is not None:
            report.add(src.path, raw.key, raw.error.reason)
            continue
        extra = sorted(set(raw.fields) - expected_fields)
        if extra:
            report.add(
                src.path,
                raw.key,
                f"unexpected field(s) {extra}; the manifest's cameras are {list(src.recorded_cameras)}",
            )
        joints.append(raw.meta["joints"])
        actions.append(raw.meta["action"])
        if len(raw.meta["cam_timestamp"]) != len(src.recorded_cameras):
            report.add(
                src.path,
                raw.key,
                f"cam_timestamp holds {len(raw.meta['cam_timestamp'])} values, expected {len(src.recorded_cameras)}",
            )
        if decode:
            for c, data in raw.jpegs.items():
                img = decode_jpeg(data)
                if img is None:
                    report.add(src.path, raw.key, f"camera {c!r}: JPEG does not decode")
                else:
                    shapes[c].add(img.shape[:2])
    if not has_end_marker(src.path):
        report.add(src.path, None, "no end-of-archive marker: the file was cut short (copy it again or re-record)")
    if len(joints) != src.length:
        return
    j, a = np.asarray(joints), np.asarray(actions)
    if sidecar_joints is not None and not np.allclose(j, sidecar_joints, atol=1e-9):
        report.add(src.path, None, f"joints differ from the sidecar {sidecar_path.name}")
    for name, x in (("joints", j), ("action", a)):
        if not (np.allclose(x.min(0), entry[f"{name}_min"]) and np.allclose(x.max(0), entry[f"{name}_max"])):
            report.add(src.path, None, f"{name} min/max differ from the manifest entry")
