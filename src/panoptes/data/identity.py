"""What a dataset *is*, as a few hashes: so two collections from the same seeds, on two machines, can
be shown to be the same demonstrations (or not).

Per episode, in the order of their collection seeds:
- ``trajectory``: sha256 of the recorded joints and actions of every step (float64, step order), the
  numbers training learns from;
- ``images``: sha256 of every step's JPEG bytes, camera by camera. Rendering (OpenGL rasterisation)
  and JPEG encoding may differ between machines and libraries while the trajectories agree, so this
  one is kept apart.
The dataset's hashes are those of the per-episode hashes in seed order. The result is stored beside
the manifest (``identity.json``), keyed by the manifest's own hash, so it is computed once.
"""

from __future__ import annotations

import hashlib
import json
import tarfile
from pathlib import Path
from typing import Any

import numpy as np

from panoptes.data.schema import META_FIELD
from panoptes.data.writer import MANIFEST, atomic_write_text, read_manifest
from panoptes.keys import ACTION, JOINTS, META_INDEX

IDENTITY = "identity.json"  # not a key: the file beside the manifest


def episode_hashes(shard: Path) -> tuple[str, str, int]:
    """-> (trajectory sha256, images sha256, steps) of one episode's shard."""
    metas: dict[int, dict[str, Any]] = {}
    images: dict[tuple[str, str], bytes] = {}  # (step index, camera field) -> JPEG bytes
    with tarfile.open(shard) as tar:
        for member in tar:
            f = tar.extractfile(member)
            if f is None:
                continue
            key, _, field = member.name.partition(".")
            if field == META_FIELD:
                meta = json.loads(f.read())
                metas[int(meta[META_INDEX])] = meta
            elif field.endswith(".jpg"):
                images[(key.rsplit("_", 1)[-1], field)] = f.read()  # by step index: ids may differ
    order = sorted(metas)
    traj = hashlib.sha256()
    for i in order:
        traj.update(np.asarray(metas[i][JOINTS], np.float64).tobytes())
        traj.update(np.asarray(metas[i][ACTION], np.float64).tobytes())
    img = hashlib.sha256()
    for key in sorted(images):
        img.update(str(key).encode())
        img.update(images[key])
    return traj.hexdigest(), img.hexdigest(), len(order)


def dataset_identity(root: str | Path) -> dict[str, Any]:
    """Task, count, seeds and hashes of a dataset folder (cached in ``identity.json``)."""
    root = Path(root)
    manifest_bytes = (root / MANIFEST).read_bytes()
    manifest_sha = hashlib.sha256(manifest_bytes).hexdigest()
    cached = root / IDENTITY
    if cached.exists():
        try:
            have = json.loads(cached.read_text())
            if have.get("manifest_sha256") == manifest_sha:
                return have
        except (OSError, json.JSONDecodeError):
            pass
    manifest = read_manifest(root)
    episodes = sorted(manifest["episodes"], key=lambda e: int(e.get("info", {}).get("seed", -1)))
    per_episode = []
    for e in episodes:
        t, i, n = episode_hashes(root / e["shard"])
        per_episode.append(
            {
                "id": e["id"],
                "seed": e.get("info", {}).get("seed"),
                "steps": n,
                "trajectory_sha256": t,
                "images_sha256": i,
            }
        )
    identity = {
        "task": manifest.get("task"),
        "count": len(per_episode),
        "seeds": [e["seed"] for e in per_episode],
        "trajectory_sha256": _combine(e["trajectory_sha256"] for e in per_episode),
        "images_sha256": _combine(e["images_sha256"] for e in per_episode),
        "episodes": per_episode,
        "manifest_sha256": manifest_sha,
    }
    atomic_write_text(cached, json.dumps(identity, indent=1))
    return identity


def _combine(hashes) -> str:
    h = hashlib.sha256()
    for x in hashes:
        h.update(x.encode())
    return h.hexdigest()
