"""Building the frozen-feature cache: a frozen encoder run once over every frame, its features stored.

For every episode and every camera the variant needs, each frame goes through
``encoder(encoder.normalize(encoder.resize(images)))`` under ``torch.no_grad`` (optionally bf16
autocast), ``decode_batch`` steps x N_cam images per call. Optionally ``K`` colour-jittered copies per
frame are stored too (train episodes only); training then picks one at random per (window, step,
camera) and validation uses the clean one.

Layout::

    <cache_dir>/<config key>/cache.json             what the key covers (below)
    <cache_dir>/<config key>/<episode>-<content key>/
        features.npy      float16 (L, N_cam, V, F)  V = 1 + K; variant 0 is the clean frame
        joints.npy        float32 (L, J)
        action.npy        float32 (L, J)
        camera_valid.npy  bool    (L, N_cam)
        meta_ok.npy       bool    (L,)   False: the step's meta was unusable (data.skip_corrupt)
        images_ok.npy     bool    (L,)   False: one of its images was
        episode.json      id, length, V, errors (index, kind, message); written last

Why ``.npy``: ``np.load(mmap_mode="r")`` maps a file without reading it, so memory stays bounded by
the pages actually touched (the OS page cache is shared between workers), shuffled windows are random
reads, files are written incrementally through ``open_memmap`` (one decode batch in RAM while
building), and no new dependency is needed. Why float16: half the disk and page cache of float32;
frozen-encoder features sit well inside its range (checked: out-of-range raises) and its relative
error (5e-4) is below what bf16 autocast costs.

**Keys.** The config key hashes the encoder's ``identity()`` (name, weights file and its size/mtime,
spec), ``input_size`` and ``center_crop``, the camera list, the precision, the jitter variants and
jitter identity, and the dataset folder. The content key of each episode hashes its manifest entry
and its shard's size and mtime. A change to the config builds a new cache folder; a change to the
data rebuilds only the episodes that changed (stale episode folders are removed, new episodes are
added). Each episode folder is built under a temporary name and renamed into place when complete.

Training reads the cache back through ``panoptes.data.feature_dataset.FeatureWindows``.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import socket
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from panoptes import threads
from panoptes.config import FeaturePrecision
from panoptes.cpu import has_amx_bf16
from panoptes.data.corruption import CorruptionCounts
from panoptes.data.reader import EpisodeSource, episode_sources, iter_step_chunks
from panoptes.data.writer import atomic_write_text, read_manifest
from panoptes.keys import CACHED_STEP_ARRAYS, FEATURES
from panoptes.progress import Progress

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
CACHE_FOLDER = "features"  # not a key: the default cache folder inside the dataset
_FP16_MAX = float(np.finfo(np.float16).max)

JitterFn = Callable[[torch.Tensor, torch.Generator], torch.Tensor]  # (M, 3, S, S) [0, 1] -> same, own draw per image


def _digest(payload: Any) -> str:
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:16]


class CacheEncoder(Protocol):
    """What the cache needs of an encoder (a ``panoptes.encoders.VisionEncoder`` is one; training passes
    the policy's own in, so data never imports the encoders): ``spec.input_size``/``spec.feature_dim``,
    ``identity()`` for the key, ``resize``/``normalize``/``__call__``, and an ``nn.Module``'s mode and
    parameters."""

    spec: Any  # has input_size and feature_dim
    training: bool

    def identity(self) -> dict[str, Any]: ...
    def resize(self, images: torch.Tensor) -> torch.Tensor: ...
    def normalize(self, x: torch.Tensor) -> torch.Tensor: ...
    def __call__(self, pixels: torch.Tensor) -> torch.Tensor: ...
    def parameters(self) -> Iterator[torch.nn.Parameter]: ...
    def eval(self) -> Any: ...
    def train(self, mode: bool = True) -> Any: ...


class FeatureJitter(Protocol):
    """The colour jitter of the cache's jittered copies (``panoptes.policy.augment.CacheJitter`` is the
    policy's, passed in by training): float (M, 3, S, S) in [0, 1] -> same, one draw per image from
    ``generator``; ``identity`` names the function and its settings (part of the cache key)."""

    identity: str

    def __call__(self, images: torch.Tensor, generator: torch.Generator) -> torch.Tensor: ...


@dataclass(frozen=True, kw_only=True)
class CacheSettings:
    cameras: tuple[str, ...]
    center_crop: bool = True
    precision: FeaturePrecision = FeaturePrecision.FP32
    jitter_variants: int = 0  # K jittered copies per frame, train episodes only
    jitter_id: str | None = None  # identity of the jitter function and its settings (part of the key)
    decode_batch: int = 8
    skip_corrupt: bool = False

    def __post_init__(self) -> None:
        if self.precision not in set(FeaturePrecision):
            raise ValueError(
                f"feature precision must be one of {[p.value for p in FeaturePrecision]}, got {self.precision!r}"
            )
        precision = FeaturePrecision(self.precision)
        if precision is FeaturePrecision.AUTO:  # resolved here, so the cache key names what was built
            precision = FeaturePrecision.BF16 if has_amx_bf16() else FeaturePrecision.FP32
        object.__setattr__(self, "precision", precision)
        if self.jitter_variants < 0:
            raise ValueError(f"jitter_variants must be >= 0, got {self.jitter_variants}")
        if self.jitter_variants and not self.jitter_id:
            raise ValueError("jitter_variants > 0 needs a jitter function and its jitter_id")


@dataclass(frozen=True, kw_only=True)
class EpisodeFeatures:
    episode_id: str
    path: Path
    length: int
    n_variants: int
    errors: tuple[dict[str, Any], ...] = ()

    def load(self, name: str, mmap: bool = False) -> np.ndarray:
        return np.load(self.path / f"{name}.npy", mmap_mode="r" if mmap else None)


@dataclass(kw_only=True)
class FeatureCache:
    path: Path  # the config folder
    key: str
    payload: dict[str, Any]
    episodes: list[EpisodeFeatures]  # manifest order
    built: list[str] = field(default_factory=list)  # episode ids computed by this call
    reused: list[str] = field(default_factory=list)
    removed: list[str] = field(default_factory=list)  # stale episode folders deleted
    stats: CorruptionCounts = field(default_factory=CorruptionCounts)  # corruption met while building


def cache_key(encoder: CacheEncoder, settings: CacheSettings, root: Path) -> tuple[str, dict[str, Any]]:
    payload = {
        "format": FORMAT_VERSION,
        "encoder": encoder.identity(),
        "input_size": int(encoder.spec.input_size),
        "center_crop": settings.center_crop,
        "cameras": list(settings.cameras),
        "precision": settings.precision.value,
        "jitter_variants": settings.jitter_variants,
        "jitter": settings.jitter_id if settings.jitter_variants else None,
        "dataset": str(root.resolve()),
    }
    return _digest(payload), payload


def content_key(entry: dict[str, Any], shard: Path) -> str:
    st = shard.stat()
    return _digest({"entry": entry, "size": st.st_size, "mtime_ns": st.st_mtime_ns})


def build_feature_cache(
    root: str | os.PathLike,
    encoder: CacheEncoder,
    settings: CacheSettings,
    *,
    cache_dir: str | os.PathLike | None = None,
    jitter: JitterFn | None = None,
    image_hw: tuple[int, int] | None = None,
) -> FeatureCache:
    """Build what is missing or stale and return the cache (reused episodes are not touched)."""
    threads.configure(why="the feature cache")  # the free cores, unless chosen already
    root = Path(root)
    manifest = read_manifest(root)
    if settings.jitter_variants and jitter is None:
        raise ValueError("jitter_variants > 0 needs a jitter function")
    key, payload = cache_key(encoder, settings, root)
    cfg_dir = Path(cache_dir if cache_dir is not None else root / CACHE_FOLDER) / key
    cfg_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(cfg_dir / "cache.json", json.dumps(payload, indent=1, sort_keys=True, default=str))
    cache = FeatureCache(path=cfg_dir, key=key, payload=payload, episodes=[])
    wanted = {}
    for entry, src in zip(manifest["episodes"], episode_sources(root, manifest)):
        wanted[f"{src.episode_id}-{content_key(entry, src.path)}"] = src
    _remove_stale(cfg_dir, set(wanted), cache)
    for name in wanted:
        final = cfg_dir / name
        problem = cached_episode_problem(final) if (final / "episode.json").exists() else None
        if problem is not None:  # a damaged entry (a truncated file, a disk error): build it again
            log.warning("feature cache entry %s: %s; rebuilding it", final, problem)
            shutil.rmtree(final)
    todo = sum(s.length for n, s in wanted.items() if not (cfg_dir / n / "episode.json").exists())
    progress = Progress(todo, f"feature cache ({getattr(encoder, 'name', 'encoder')})", "steps") if todo else None
    for name, src in wanted.items():
        final = cfg_dir / name
        if not (final / "episode.json").exists():
            _build_episode(src, final, encoder, settings, jitter, image_hw, cache.stats)
            cache.built.append(src.episode_id)
            progress.update(src.length)
        else:
            cache.reused.append(src.episode_id)
        info = json.loads((final / "episode.json").read_text())
        cache.episodes.append(
            EpisodeFeatures(
                episode_id=src.episode_id,
                path=final,
                length=info["length"],
                n_variants=info["n_variants"],
                errors=tuple(info["errors"]),
            )
        )
    if progress is not None:
        progress.close()
    if cache.built:
        log.info("feature cache %s: built %d episode(s), reused %d", cfg_dir, len(cache.built), len(cache.reused))
    return cache


def cached_episode_problem(folder: Path) -> str | None:
    """What is wrong with a committed cache entry (naming the file), or None when it reads back whole:
    ``episode.json`` parses, and every array maps with the episode's length as its first axis."""
    try:
        info = json.loads((folder / "episode.json").read_text())
        length = int(info["length"])
        int(info["n_variants"]), list(info["errors"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        return f"{folder / 'episode.json'} is unreadable ({type(e).__name__}: {e})"
    arrays = sorted(folder.glob("*.npy"))
    if not any(p.name == "features.npy" for p in arrays):
        return f"{folder / 'features.npy'} is missing"
    for path in arrays:
        try:
            shape = np.load(path, mmap_mode="r").shape
        except (OSError, ValueError) as e:
            return f"{path} is truncated or damaged ({e})"
        if not shape or shape[0] != length:
            return f"{path} has shape {shape}, the episode has {length} steps"
    return None


def _remove_stale(cfg_dir: Path, wanted: set[str], cache: FeatureCache) -> None:
    host = socket.gethostname()
    for d in cfg_dir.iterdir():
        if not d.is_dir() or d.name in wanted:
            continue
        if d.name.startswith(".building-"):  # .building-<name>-<host>-<pid>: leave live builders alone
            *_, d_host, pid = d.name.rsplit("-", 2)
            if d_host != host or _alive(int(pid)):
                continue
        else:
            cache.removed.append(d.name)
        shutil.rmtree(d, ignore_errors=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _build_episode(
    src: EpisodeSource,
    final: Path,
    encoder: CacheEncoder,
    settings: CacheSettings,
    jitter: JitterFn | None,
    image_hw: tuple[int, int] | None,
    stats: CorruptionCounts,
) -> None:
    tmp = final.parent / f".building-{final.name}-{socket.gethostname()}-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        seed = int(hashlib.sha256(final.name.encode()).hexdigest()[:15], 16)  # reproducible jitter per episode content
        _compute_episode(src, tmp, encoder, settings, jitter, image_hw, stats, seed)
        try:
            os.rename(tmp, final)  # the commit point
        except OSError:
            if not (final / "episode.json").exists():  # someone else committed it meanwhile otherwise
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _compute_episode(
    src: EpisodeSource,
    out: Path,
    encoder: CacheEncoder,
    settings: CacheSettings,
    jitter: JitterFn | None,
    image_hw: tuple[int, int] | None,
    stats: CorruptionCounts,
    seed: int,
) -> None:
    L, N, J = src.length, len(settings.cameras), src.n_joints
    V = 1 + (settings.jitter_variants if src.split == "train" else 0)
    F = int(encoder.spec.feature_dim)
    params = list(encoder.parameters())
    device = params[0].device if params else torch.device("cpu")
    features = np.lib.format.open_memmap(out / f"{FEATURES}.npy", mode="w+", dtype=np.float16, shape=(L, N, V, F))
    joints, action = np.zeros((L, J), np.float32), np.zeros((L, J), np.float32)
    valid = np.zeros((L, N), bool)
    meta_ok, images_ok = np.zeros(L, bool), np.zeros(L, bool)
    errors: list[dict[str, Any]] = []
    generator = torch.Generator(device=device).manual_seed(seed)
    was_training = encoder.training
    encoder.eval()
    try:
        for chunk in iter_step_chunks(
            src,
            settings.cameras,
            decode_batch=settings.decode_batch,
            skip_corrupt=settings.skip_corrupt,
            image_hw=image_hw,
        ):
            idx = chunk.indices
            joints[idx], action[idx], valid[idx] = chunk.joints, chunk.action, chunk.camera_valid
            meta_ok[idx], images_ok[idx] = chunk.meta_ok, chunk.images_ok
            for i, err in enumerate(chunk.errors):
                if err is not None:
                    errors.append(stats.count(int(idx[i]), err))
            good = [i for i in range(len(chunk)) if chunk.images[i] is not None]
            threads.govern()  # follow the other processes' load (cheap when not due)
            if good:
                images = np.stack([chunk.images[i] for i in good])  # (n, N, H, W, 3)
                feats = _encode(encoder, images, V, jitter, generator, device, settings.precision)  # (n, N, V, F)
                if not np.isfinite(feats).all() or np.abs(feats).max() > _FP16_MAX:
                    raise ValueError(
                        f"{src.path}: encoder features around {chunk.keys[good[0]]!r} are non-finite or exceed float16's range"
                    )
                features[idx[good]] = feats.astype(np.float16)
        features.flush()
    finally:
        encoder.train(was_training)
        del features
    for name, arr in zip(CACHED_STEP_ARRAYS, (joints, action, valid, meta_ok, images_ok), strict=True):
        np.save(out / f"{name}.npy", arr)
    info = {"id": src.episode_id, "length": L, "n_variants": V, "cameras": list(settings.cameras), "errors": errors}
    (out / "episode.json").write_text(json.dumps(info))


def _encode(
    encoder: CacheEncoder,
    images: np.ndarray,
    n_variants: int,
    jitter: JitterFn | None,
    generator: torch.Generator,
    device: torch.device,
    precision: FeaturePrecision,
) -> np.ndarray:
    """(n, N, H, W, 3) uint8 -> (n, N, V, F) float32: the clean frame, then V - 1 jittered copies."""
    n, N = images.shape[:2]
    x = torch.from_numpy(images.reshape(n * N, *images.shape[2:])).to(device)  # (n*N, H, W, 3)
    out = []
    with torch.no_grad():
        pixels = encoder.resize(x)  # (n*N, 3, S, S) in [0, 1]
        for v in range(n_variants):
            p = pixels if v == 0 else jitter(pixels, generator)
            with torch.autocast(
                device_type=device.type, dtype=torch.bfloat16, enabled=precision is FeaturePrecision.BF16
            ):
                f = encoder(encoder.normalize(p))  # (n*N, F)
            out.append(f.float().reshape(n, N, -1))
    return torch.stack(out, dim=2).cpu().numpy()
