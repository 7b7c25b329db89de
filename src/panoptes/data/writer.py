"""The one shard writer: atomic episodes plus a manifest.

Every producer (simulator, teleoperation, tests) writes through ``ShardWriter``. Each episode becomes
its own webdataset tar shard, streamed to a temporary file and renamed into place only when the
episode is committed, so a crash or Ctrl-C never leaves a half episode behind and never touches the
episodes already written. The manifest is rewritten atomically after every commit; should it be lost
or lag behind, it is rebuilt from the per-episode sidecar files on the next open.

**One folder, one writer.** A writer holds an exclusive OS lock (``panoptes.locks``: ``fcntl.flock`` on the folder,
released by the kernel when the process dies) for as long as it lives; a writer in another process is
refused with the holder's pid. Writers in the same process share the lock. Only temporary files of
processes that are gone are swept.

**Recovery on open.** A ``*.json`` that is not a sidecar (notes, a broken file) is reported and left
alone. A shard whose sidecar is missing gets its sidecar rebuilt from the shard (the manifest's entry
supplies the producer's notes); a shard that cannot be read either is reported, kept on disk and left
out of the manifest, and its id is never reused.
"""

from __future__ import annotations

import json
import logging
import os
import tarfile
import tempfile
import weakref
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from panoptes import signals
from panoptes.data.schema import META_FIELD, SCHEMA_VERSION, StepRecord, image_field, sample_key
from panoptes.errors import DataError, MissingFileError, PathError, on_path
from panoptes.keys import (
    ACTION,
    CAM_TIMESTAMP,
    CAM_VALID,
    JOINTS,
    META_EPISODE,
    META_INDEX,
    META_TIMESTAMP,
    SIDECAR_ENTRY,
    Sidecar,
    StepMeta,
)
from panoptes.locks import FolderLock
from panoptes.robot.description import RobotDescription

MANIFEST = "manifest.json"
# header keys that say what the data is; a folder is only ever added to with the same ones
DEFINING_KEYS = ("description_id", "cameras", "obs_hz", "control_hz", "task", "source", "image_size")
log = logging.getLogger(__name__)


def current_umask() -> int:
    """The process's umask, read without changing it (``/proc/self/status``; else set and put back)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def share_as_umask_says(fd: int) -> None:
    """``mkstemp`` makes files 0600; a finished file gets the mode an ordinary ``open`` would give it."""
    os.fchmod(fd, 0o666 & ~current_umask())


def atomic_write_text(path: Path, text: str) -> None:
    """Write a file so readers see the old content or the new, never a mix."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
            share_as_umask_says(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def encode_jpeg(rgb: np.ndarray, quality: int) -> bytes:
    import cv2

    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"images must be uint8 (H, W, 3) RGB, got {rgb.dtype} {rgb.shape}")
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError(f"OpenCV failed to JPEG-encode an image of shape {rgb.shape}")
    return buf.tobytes()


@dataclass(kw_only=True)
class EpisodeEntry:
    id: str
    shard: str
    length: int
    split: str
    joints_min: list[float]
    joints_max: list[float]
    action_min: list[float]
    action_max: list[float]
    info: dict[str, Any] = field(default_factory=dict)  # producer's notes: task seed, expert score...


class EpisodeRecorder:
    """Streams one episode's steps to a temporary shard; ``commit()`` makes it permanent.

    Used as a context manager: leaving the block normally commits, an exception discards (or saves,
    with ``on_error="save"``), so what is on disk is always whole episodes.
    """

    def __init__(self, writer: ShardWriter, episode_id: str, on_error: str = "discard") -> None:
        import webdataset as wds

        if on_error not in ("discard", "save"):
            raise ValueError(f"on_error must be 'discard' or 'save', got {on_error!r}")
        self.writer = writer
        self.episode_id = episode_id
        self.on_error = on_error
        self.final = writer.root / f"{episode_id}.tar"
        if self.final.exists():
            raise FileExistsError(f"episode {episode_id!r} already exists at {self.final}; choose a new id")
        with on_path(writer.root, f"start episode {episode_id} in"):
            fd, tmp = tempfile.mkstemp(dir=writer.root, prefix=f".{episode_id}.pid{os.getpid()}.", suffix=".tar.tmp")
        share_as_umask_says(fd)
        self._tmp = Path(tmp)
        self._file = os.fdopen(fd, "wb")
        self._tar = wds.TarWriter(self._file)
        self._joints: list[np.ndarray] = []
        self._actions: list[np.ndarray] = []
        self.closed = False

    def __len__(self) -> int:
        return len(self._joints)

    def add(self, step: StepRecord) -> None:
        if self.closed:
            raise RuntimeError(f"episode {self.episode_id} is already committed or discarded")
        w = self.writer
        if step.episode_id != self.episode_id or step.index != len(self._joints):
            raise ValueError(f"expected step {self.episode_id}/{len(self._joints)}, got {step.episode_id}/{step.index}")
        names = [f.camera for f in step.frames]
        if names != list(w.cameras):
            raise ValueError(f"step frames must be the writer's cameras in order {list(w.cameras)}, got {names}")
        size = list(step.frames[0].image.shape[:2]) if step.frames else None
        if w.header["image_size"] is None:
            w.header["image_size"] = size
        if any(list(f.image.shape[:2]) != w.header["image_size"] for f in step.frames):
            raise DataError(
                f"{w.root} holds {w.header['image_size']} (H, W) images; this step's are "
                f"{[list(f.image.shape[:2]) for f in step.frames][:3]}",
                hint="write images of one size per folder: choose a new folder for another size",
            )
        if step.joints.shape != (w.n_joints,):
            raise ValueError(f"joints must have shape ({w.n_joints},), got {step.joints.shape}")
        sample: dict[str, Any] = {"__key__": sample_key(step.episode_id, step.index)}
        for frame in step.frames:
            sample[image_field(frame.camera)] = encode_jpeg(frame.image, w.jpeg_quality)
        meta: StepMeta = {
            META_EPISODE: step.episode_id,
            META_INDEX: step.index,
            META_TIMESTAMP: float(step.timestamp),
            JOINTS: [float(x) for x in step.joints],
            ACTION: [float(x) for x in step.action],
            CAM_TIMESTAMP: [float(f.timestamp) for f in step.frames],
            CAM_VALID: [bool(f.valid) for f in step.frames],
        }
        sample[META_FIELD] = json.dumps(meta).encode()
        with on_path(w.root, f"write episode {self.episode_id} to"):
            self._tar.write(sample)
        self._joints.append(np.asarray(step.joints, dtype=np.float64))
        self._actions.append(np.asarray(step.action, dtype=np.float64))

    def commit(self, info: dict[str, Any] | None = None) -> EpisodeEntry | None:
        """Make the episode permanent. An empty episode is discarded and returns None."""
        if self.closed:
            raise RuntimeError(f"episode {self.episode_id} is already committed or discarded")
        if not self._joints:
            self.discard()
            return None
        try:
            with on_path(self.writer.root, f"write episode {self.episode_id} to"):
                self._tar.close()  # closes the file too
        except BaseException:
            self.discard()
            raise
        self.closed = True
        j, a = np.stack(self._joints), np.stack(self._actions)
        entry = EpisodeEntry(
            id=self.episode_id,
            shard=self.final.name,
            length=len(j),
            split=self.writer.split_for(self.writer.n_episodes),
            joints_min=j.min(0).tolist(),
            joints_max=j.max(0).tolist(),
            action_min=a.min(0).tolist(),
            action_max=a.max(0).tolist(),
            info=dict(info or {}),
        )
        sidecar: Sidecar = {SIDECAR_ENTRY: entry.__dict__, JOINTS: j.tolist()}
        # Sidecar, shard and manifest go to disk as one step: a signal waits until all three are
        # written. After a SIGKILL (or power loss) in between, the next open adopts the episode from
        # its sidecar and shard (the ground truth) and says so.
        with signals.held(), on_path(self.writer.root, f"commit episode {self.episode_id} to"):
            try:
                atomic_write_text(self.writer.root / f"{self.episode_id}.json", json.dumps(sidecar))
            except BaseException:
                self._tmp.unlink(missing_ok=True)
                raise
            os.replace(self._tmp, self.final)  # the episode exists from here
            self.writer._committed(entry)
        return entry

    def discard(self) -> None:
        if self.closed:
            return
        self.closed = True
        try:
            self._tar.close()
        except OSError:  # a full disk cannot take the tar's last blocks: the file goes anyway
            pass
        finally:
            self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> EpisodeRecorder:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if self.closed:
            return
        if exc_type is None or self.on_error == "save":
            self.commit()
        else:
            self.discard()


class ShardWriter:
    """Writes a dataset folder: one tar shard per episode, sidecars, and ``manifest.json``.

    Re-opening an existing folder appends to it; it must have been written for the same robot
    and cameras.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        robot: RobotDescription,
        cameras: Sequence[str] | None = None,
        obs_hz: float = 10.0,
        control_hz: float = 30.0,
        source: str = "unknown",
        task: str | None = None,
        image_size: tuple[int, int] | None = None,
        jpeg_quality: int = 90,
        val_every: int = 10,
    ) -> None:
        self.root = Path(root)
        if self.root.exists() and not self.root.is_dir():
            raise PathError(f"{self.root} is a file, not a dataset folder", hint="choose another output folder (--out)")
        with on_path(self.root, "create the dataset folder"):
            self.root.mkdir(parents=True, exist_ok=True)
        self.robot = robot
        self.cameras = list(cameras) if cameras is not None else robot.camera_names
        for c in self.cameras:
            robot.camera(c)
        self.n_joints = robot.n_joints
        self.jpeg_quality = int(jpeg_quality)
        if val_every < 2:
            raise ValueError(f"val_every must be >= 2 (every n-th episode is held out), got {val_every}")
        self.val_every = val_every
        self.header = {
            "schema_version": SCHEMA_VERSION,
            "robot": robot.name,
            "description_id": robot.description_id,
            "joint_names": robot.joint_names,
            "cameras": self.cameras,
            "obs_hz": float(obs_hz),
            "control_hz": float(control_hz),
            "source": source,
            "task": task,
            "image_size": list(image_size) if image_size is not None else None,  # (H, W); else the first frame's
            "val_every": val_every,
        }
        with on_path(self.root, "open the dataset folder"):
            self._lock = FolderLock.acquire(  # before touching anything in the folder
                self.root,
                busy="{root} is being written by another process ({holder}); two writers into one folder lose episodes",
                hint="wait for it to finish (or stop it), or write to another folder",
            )
        weakref.finalize(self, self._lock.release)
        with on_path(self.root, "write to the dataset folder"):
            for stale in self.root.glob(".*.tmp"):  # leftovers of an interrupted episode, not of a live writer
                if not _written_by_live_process(stale):
                    stale.unlink(missing_ok=True)
            self.unreadable: list[str] = []  # shards kept on disk but out of the manifest (see _recover)
            self.entries: list[EpisodeEntry] = self._recover()
            self._write_manifest()

    def close(self) -> None:
        """Release the folder (also done when the writer is garbage-collected or the process dies)."""
        self._lock.release()

    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def n_episodes(self) -> int:
        return len(self.entries)

    def split_for(self, episode_number: int) -> str:
        return "val" if episode_number % self.val_every == self.val_every - 1 else "train"

    def episode(self, episode_id: str | None = None, on_error: str = "discard") -> EpisodeRecorder:
        if episode_id is None:
            episode_id = self.next_episode_id()
        return EpisodeRecorder(self, episode_id, on_error=on_error)

    def next_episode_id(self) -> str:
        taken = {e.id for e in self.entries} | {p.stem for p in self.root.glob("*.tar")}  # unreadable ones too
        n = len(self.entries)
        while f"ep{n:06d}" in taken:
            n += 1
        return f"ep{n:06d}"

    def _recover(self) -> list[EpisodeEntry]:
        path = self.root / MANIFEST
        entries: dict[str, EpisodeEntry] = {}
        known: dict[str, dict[str, Any]] = {}  # the old manifest's entries, for rebuilding lost sidecars
        old = None
        if path.exists():
            old = _read_old_manifest(path)
            if old is not None:
                self._check_same_data(path, old)
            known = {e["id"]: e for e in (old or {}).get("episodes", []) if isinstance(e, dict) and "id" in e}
        # Sidecars are the ground truth: an episode exists when its shard and sidecar both do.
        for sidecar in sorted(self.root.glob("*.json")):
            if sidecar.name == MANIFEST:
                continue
            entry = _sidecar_entry(sidecar)
            if entry is not None and (self.root / entry.shard).exists():
                entries[entry.id] = entry
                if old is not None and entry.id not in known:
                    log.warning("%s: episode %s was committed but is not in the manifest (its writer stopped "
                                "before the manifest was updated): adopted", self.root, entry.id)  # fmt: skip
        for shard in sorted(self.root.glob("*.tar")):  # shards whose sidecar is gone
            if shard.stem in entries:
                continue
            try:
                entry = self._rebuild_sidecar(shard, known.get(shard.stem), len(entries))
            except (tarfile.TarError, OSError, ValueError, KeyError) as e:
                self.unreadable.append(shard.name)
                log.warning(
                    "%s has no sidecar and cannot be read (%s): kept on disk, left out of the manifest", shard, e
                )
                continue
            log.warning("%s had no sidecar %s.json: rebuilt it from the shard", shard, shard.stem)
            entries[entry.id] = entry
        return sorted(entries.values(), key=lambda e: e.id)

    def _check_same_data(self, path: Path, old: dict[str, Any]) -> None:
        """Every setting that defines the data must match what the folder holds: a rerun with another
        rate, task, image size, source, robot or cameras must not relabel the episodes there."""
        old = {**old, "image_size": _render_size(old)}
        if self.header["image_size"] is None:  # not said: the folder's (checked again on every frame)
            self.header["image_size"] = old["image_size"]
        differ = [k for k in DEFINING_KEYS if k in old and old[k] is not None and old[k] != self.header[k]]
        if differ:
            theirs = ", ".join(f"{k}={old[k]!r}" for k in differ)
            ours = ", ".join(f"{k}={self.header[k]!r}" for k in differ)
            raise DataError(
                f"{self.root} holds data written with {theirs}; this writer would add {ours}",
                hint=f"write to a new folder, or use the settings the folder was written with ({path.name})",
            )

    def _rebuild_sidecar(self, shard: Path, known: dict[str, Any] | None, position: int) -> EpisodeEntry:
        joints, actions = read_shard_trajectory(shard, self.n_joints)
        j, a = np.asarray(joints, dtype=np.float64), np.asarray(actions, dtype=np.float64)
        entry = EpisodeEntry(
            id=shard.stem,
            shard=shard.name,
            length=len(j),
            split=known["split"] if known else self.split_for(position),
            joints_min=j.min(0).tolist(),
            joints_max=j.max(0).tolist(),
            action_min=a.min(0).tolist(),
            action_max=a.max(0).tolist(),
            info={**(known or {}).get("info", {}), "sidecar_rebuilt": True},
        )
        sidecar: Sidecar = {SIDECAR_ENTRY: entry.__dict__, JOINTS: j.tolist()}
        atomic_write_text(shard.with_suffix(".json"), json.dumps(sidecar))
        return entry

    def _committed(self, entry: EpisodeEntry) -> None:
        self.entries.append(entry)
        self._write_manifest()

    def _write_manifest(self) -> None:
        atomic_write_text(self.root / MANIFEST, json.dumps(build_manifest(self.header, self.entries), indent=1))


def _written_by_live_process(tmp: Path) -> bool:
    """``.<episode>.pid<N>.<random>.tar.tmp``: is process N alive (this one included)?"""
    for part in tmp.name.split("."):
        if part.startswith("pid") and part[3:].isdigit():
            try:
                os.kill(int(part[3:]), 0)
            except ProcessLookupError:
                return False
            except PermissionError:
                return True
            return True
    return False  # an older writer's name: the folder lock says nobody writes now


def _render_size(manifest: dict[str, Any]) -> list[int] | None:
    """(H, W) of the folder's images from its header, or from the first episode's ``render`` note
    ([width, height], what ``sim collect`` records), or None."""
    if manifest.get("image_size") is not None:
        return list(manifest["image_size"])
    for e in manifest.get("episodes", []):
        render = e.get("info", {}).get("render") if isinstance(e, dict) else None
        if isinstance(render, list) and len(render) == 2:
            return [int(render[1]), int(render[0])]
    return None


def _read_old_manifest(path: Path) -> dict[str, Any] | None:
    """The manifest being replaced, or None when it is unreadable (it is rebuilt from the sidecars)."""
    try:
        old = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        log.warning("%s is unreadable (%s): rebuilding it from the episode sidecars", path, e)
        return None
    return old if isinstance(old, dict) else None


def _sidecar_entry(path: Path) -> EpisodeEntry | None:
    """The entry of an episode sidecar; None (with a warning naming the file) for other JSON files."""
    try:
        data = json.loads(path.read_text())
        return EpisodeEntry(**data[SIDECAR_ENTRY])
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError) as e:
        log.warning("%s is not an episode sidecar (%s: %s): ignored", path, type(e).__name__, e)
        return None


def read_shard_trajectory(shard: Path, n_joints: int) -> tuple[list[list[float]], list[list[float]]]:
    """(joints, actions) per step, from the ``meta.json`` of every sample of a shard, in step order."""
    steps: dict[int, dict[str, Any]] = {}
    with tarfile.open(shard) as tar:
        for member in tar:
            if member.name.endswith("." + META_FIELD):
                meta = json.loads(tar.extractfile(member).read())
                steps[int(meta[META_INDEX])] = meta
    if not steps or sorted(steps) != list(range(len(steps))):
        raise ValueError(f"steps {sorted(steps)[:5]}... are not 0..{len(steps) - 1}")
    joints = [steps[i][JOINTS] for i in range(len(steps))]
    if any(len(q) != n_joints for q in joints):
        raise ValueError(f"joints do not have {n_joints} values")
    return joints, [steps[i][ACTION] for i in range(len(steps))]


def build_manifest(header: dict[str, Any], entries: list[EpisodeEntry]) -> dict[str, Any]:
    stats: dict[str, Any] = {}
    if entries:
        for name in (JOINTS, ACTION):
            stats[name] = {
                "min": np.min([getattr(e, f"{name}_min") for e in entries], axis=0).tolist(),
                "max": np.max([getattr(e, f"{name}_max") for e in entries], axis=0).tolist(),
            }
    return {
        **header,
        "n_episodes": len(entries),
        "n_steps": sum(e.length for e in entries),
        "splits": {s: [e.id for e in entries if e.split == s] for s in ("train", "val")},
        "stats": stats,
        "episodes": [e.__dict__ for e in entries],
    }


class DatasetMissingError(MissingFileError):
    pass


def read_json_file(path: Path, what: str) -> Any:
    """A JSON file of the dataset; unreadable or invalid JSON raises ``DataError`` naming the file."""
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as e:
        raise DataError(f"{path}: cannot read the {what} ({e})") from None
    except json.JSONDecodeError as e:
        raise DataError(f"{path}: the {what} is not valid JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None


def check_finite_numbers(node: Any, path: Path, where: str) -> None:
    """NaN or infinity anywhere in the manifest's statistics or episode ranges: name the key."""
    if isinstance(node, dict):
        for k, v in node.items():
            check_finite_numbers(v, path, f"{where}.{k}" if where else str(k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            check_finite_numbers(v, path, f"{where}[{i}]")
    elif isinstance(node, float) and not np.isfinite(node):
        raise DataError(
            f"{path}: {where} is {node}; the manifest's statistics must be finite numbers",
            hint=f"delete {path.name}: the next `panoptes sim collect` into the folder rebuilds it from the episodes",
        )


def read_manifest(root: str | os.PathLike) -> dict[str, Any]:
    path = Path(root) / MANIFEST
    if not path.exists():
        raise DatasetMissingError(
            f"no {MANIFEST} in {root}; it is not a panoptes dataset (write one with `panoptes sim collect` "
            "or `panoptes teleop record`)"
        )
    manifest = read_json_file(path, "dataset manifest")
    if not isinstance(manifest, dict):
        raise DataError(f"{path}: the dataset manifest must be a JSON object, got {type(manifest).__name__}")
    if manifest.get("schema_version") != SCHEMA_VERSION:
        raise DataError(
            f"{path}: schema_version {manifest.get('schema_version')!r}, this panoptes reads {SCHEMA_VERSION}"
        )
    for key in ("episodes", "splits", "cameras"):
        if key not in manifest:
            raise DataError(f"{path}: the dataset manifest has no {key!r} entry")
    check_finite_numbers(manifest.get("stats", {}), path, "stats")
    for e in manifest["episodes"]:
        check_finite_numbers(
            {k: v for k, v in e.items() if k.endswith(("_min", "_max"))}, path, f"episode {e.get('id')}"
        )
    return manifest
