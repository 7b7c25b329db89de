"""Reading demonstration shards: decoded steps and corruption errors.

One shard holds one episode (``panoptes.data.writer``). ``iter_step_chunks`` streams a shard's samples
in order, parses each ``meta.json`` and decodes the JPEGs of the requested cameras with OpenCV
(BGR -> RGB on the way out), ``decode_batch`` steps at a time. Decoding happens wherever the iterator
runs, i.e. inside the DataLoader workers, and only the windows' batches cross the process boundary.

Corruption (a sample that does not parse or decode, a truncated or short shard) raises
``CorruptSampleError`` / ``CorruptShardError`` naming the shard file and the sample key. With
``skip_corrupt=True`` it is reported in the chunk instead (``meta_ok``/``images_ok`` False and the
error attached), so the caller can drop what depended on it and count it; nothing is made up.

Checking a whole dataset against its manifest is ``panoptes.data.validate``.
"""

from __future__ import annotations

import json
import math
import os
import tarfile
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from panoptes.data.schema import META_FIELD, image_field, sample_key
from panoptes.data.writer import read_manifest
from panoptes.errors import UserError
from panoptes.keys import ACTION, CAM_VALID, JOINTS, META_EPISODE, META_INDEX, META_TIMESTAMP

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
class RawSample:
    """One sample as read from the tar, nothing decoded: its meta (None when unusable), the JPEG bytes of
    the cameras asked for, every field name it holds, and the error that made it unusable, if any."""

    index: int
    key: str
    meta: dict[str, Any] | None
    jpegs: dict[str, bytes]
    error: CorruptDataError | None = None
    fields: tuple[str, ...] = ()


def _parse_sample(
    src: EpisodeSource, index: int, key: str, fields: dict[str, bytes], cameras: Sequence[str]
) -> RawSample:
    raw = RawSample(index=index, key=key, meta=None, jpegs={}, fields=tuple(sorted(fields)))
    try:
        if META_FIELD not in fields:
            raise ValueError(f"no {META_FIELD} field (fields: {sorted(fields)})")
        meta = json.loads(fields[META_FIELD])
        if meta.get(META_INDEX) != index or meta.get(META_EPISODE) != src.episode_id:
            raise ValueError(
                f"meta names step {meta.get(META_EPISODE)!r}/{meta.get(META_INDEX)!r}, expected {src.episode_id!r}/{index}"
            )
        for name, n in ((JOINTS, src.n_joints), (ACTION, src.n_joints), (CAM_VALID, len(src.recorded_cameras))):
            if not isinstance(meta.get(name), list) or len(meta[name]) != n:
                raise ValueError(f"meta {name!r} must hold {n} values, got {meta.get(name)!r}")
        if not (np.isfinite(meta[JOINTS]).all() and np.isfinite(meta[ACTION]).all()):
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


def _later_index(episode_id: str, key: str, index: int, stop: int) -> int | None:
    """The step of ``key`` when it is a later sample of the same episode (samples went missing)."""
    prefix = f"{episode_id}_"
    tail = key[len(prefix) :] if key.startswith(prefix) else ""
    if not tail.isdigit() or sample_key(episode_id, int(tail)) != key:
        return None
    return int(tail) if index < int(tail) < stop else None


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


def iter_raw_samples(
    src: EpisodeSource, cameras: Sequence[str], stop: int, skip_corrupt: bool, all_fields: bool = False
) -> Iterator[RawSample]:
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
                later = _later_index(src.episode_id, key, index, stop)
                if not skip_corrupt or later is None:
                    raise CorruptShardError(
                        src.path, last_key, f"found sample {key!r} where {expected!r} belongs", index
                    )
                # samples index..later-1 are missing: lose those, and go on with the one found
                lost = CorruptSampleError(src.path, expected, f"missing: the shard goes on with {key!r}")
                for i in range(index, later):
                    yield RawSample(index=i, key=sample_key(src.episode_id, i), meta=None, jpegs={}, error=lost)
                index = later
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
            yield RawSample(index=i, key=sample_key(src.episode_id, i), meta=None, jpegs={}, error=e)


def decode_jpeg(data: bytes) -> np.ndarray | None:
    """JPEG bytes -> RGB uint8 (H, W, 3); None when undecodable."""
    cv2 = _cv2()
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    return None if bgr is None else cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _decode_step(src: EpisodeSource, raw: RawSample, cameras: Sequence[str], hw: tuple[int, int] | None) -> np.ndarray:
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
    batch: list[RawSample] = []
    for raw in iter_raw_samples(src, cameras, stop, skip_corrupt):
        batch.append(raw)
        if len(batch) >= decode_batch:
            chunk, hw = _make_chunk(src, batch, cameras, col, decode, skip_corrupt, hw)
            yield chunk
            batch = []
    if batch:
        yield _make_chunk(src, batch, cameras, col, decode, skip_corrupt, hw)[0]


def _make_chunk(
    src: EpisodeSource,
    batch: list[RawSample],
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
            chunk.joints[i], chunk.action[i] = raw.meta[JOINTS], raw.meta[ACTION]
            chunk.camera_valid[i] = np.asarray(raw.meta[CAM_VALID], bool)[col]
            chunk.timestamp[i] = float(raw.meta.get(META_TIMESTAMP, math.nan))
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
