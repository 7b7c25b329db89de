"""Checking a whole dataset: every shard against the manifest and its sidecar, into one report.

``validate_dataset(root)`` reads everything and reports every problem it finds instead of raising, so
one run lists all that needs fixing (the simulator's tests call it on collected shards, ``panoptes data
validate`` on a folder). Reading the samples is ``panoptes.data.reader``'s.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from panoptes.data.reader import (
    CorruptShardError,
    EpisodeSource,
    decode_jpeg,
    episode_sources,
    has_end_marker,
    iter_raw_samples,
)
from panoptes.data.schema import META_FIELD, image_field
from panoptes.data.writer import MANIFEST, EpisodeEntry, build_manifest, read_manifest
from panoptes.keys import ACTION, CAM_TIMESTAMP, JOINTS, SIDECAR_ENTRY
from panoptes.robot.description import RobotDescription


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
    _check_one_kind_of_data(manifest, mpath, report)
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


def _check_one_kind_of_data(manifest: dict[str, Any], mpath: Path, report: DatasetReport) -> None:
    """Episodes whose own notes (``task``, ``render``, ``source_hz``) say they are other data than the
    manifest's header (a folder relabelled by an older writer, or assembled by hand)."""
    header_task, size = manifest.get("task"), manifest.get("image_size")
    tasks: dict[str, list[str]] = {}
    for e in manifest["episodes"]:
        info = e.get("info") or {}
        if info.get("task") is not None:
            tasks.setdefault(str(info["task"]), []).append(e["id"])
        render = info.get("render")
        if size is not None and isinstance(render, list) and [render[1], render[0]] != list(size):
            report.add(mpath, e["id"], f"episode rendered at {render[0]}x{render[1]}, the manifest says {size} (H, W)")
    if len(tasks) > 1 or (tasks and header_task is not None and set(tasks) != {header_task}):
        counts = ", ".join(f"{t}: {len(ids)} (e.g. {ids[0]})" for t, ids in sorted(tasks.items()))
        report.add(mpath, None, f"episodes of several tasks ({counts}) in a folder of task {header_task!r}; "
                   "one folder holds one task")  # fmt: skip


def _entries(manifest: dict[str, Any]) -> list[EpisodeEntry]:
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
        if sidecar.get(SIDECAR_ENTRY) != entry:
            report.add(sidecar_path, None, "sidecar entry differs from the manifest's")
        sidecar_joints = np.asarray(sidecar[JOINTS], dtype=np.float64)
        if sidecar_joints.shape != (src.length, src.n_joints):
            report.add(
                sidecar_path, None, f"joints have shape {sidecar_joints.shape}, expected {(src.length, src.n_joints)}"
            )
            sidecar_joints = None
    except (OSError, ValueError, KeyError) as e:
        report.add(sidecar_path, None, f"sidecar unreadable: {e}")
    expected_fields = {META_FIELD, *(image_field(c) for c in src.recorded_cameras)}
    joints, actions = [], []
    for raw in iter_raw_samples(src, src.recorded_cameras, src.length, skip_corrupt=True, all_fields=True):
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
        joints.append(raw.meta[JOINTS])
        actions.append(raw.meta[ACTION])
        if len(raw.meta[CAM_TIMESTAMP]) != len(src.recorded_cameras):
            report.add(
                src.path,
                raw.key,
                f"cam_timestamp holds {len(raw.meta[CAM_TIMESTAMP])} values, expected {len(src.recorded_cameras)}",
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
    for name, x in ((JOINTS, j), (ACTION, a)):
        if not (np.allclose(x.min(0), entry[f"{name}_min"]) and np.allclose(x.max(0), entry[f"{name}_max"])):
            report.add(src.path, None, f"{name} min/max differ from the manifest entry")
