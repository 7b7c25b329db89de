"""LeRobotDataset v3.0 (docs/formats.md §3): its layout, ``lerobot_info``, ``validate_lerobot`` and
``import_lerobot`` (export is ``panoptes.interop.lerobot_export``).

Import maps features to panoptes through the robot description: camera ``observation.images.<name>``
is the robot's camera ``<name>``, ``observation.state`` / ``action`` are joint vectors named by the
robot's joints, in model radians. A mapping file renames when the names differ::

    {"cameras": {"observation.images.cam_high": "head_tip", ...},
     "state": "observation.state", "action": "action", "camera_valid": "observation.camera_valid"}

A dataset whose cameras or joints the description lacks is refused, with the list.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from panoptes import signals
from panoptes.data.schema import StepRecord
from panoptes.data.validate import DatasetReport
from panoptes.data.writer import ShardWriter
from panoptes.errors import DataError, MissingFileError
from panoptes.interfaces import Frame
from panoptes.robot.description import RobotDescription

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
IMAGE_PREFIX = "observation.images."
STATE, CAMERA_POSE, CAMERA_VALID = "observation.state", "observation.camera_pose", "observation.camera_valid"
POSE_FIELDS = ("px", "py", "pz", "r00", "r10", "r20", "r01", "r11", "r21")  # column-major 6-D rotation
DEFAULT_FEATURES = ("timestamp", "frame_index", "episode_index", "index", "task_index")
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}


class LeRobotFormatError(DataError):
    """A LeRobotDataset folder that cannot be read or written as asked; the message names the file."""


def feature_stats(x: np.ndarray, image: bool = False) -> dict[str, Any]:
    """LeRobot's stats: min, max, mean, std, count and quantiles per dimension; images per channel
    as (3, 1, 1) in [0, 1]."""
    if image:
        return _image_stats(x)
    v = x.reshape(len(x), -1).astype(np.float64)
    out = {"min": v.min(0).tolist(), "max": v.max(0).tolist(), "mean": v.mean(0).tolist(), "std": v.std(0).tolist()}
    out["count"] = [int(len(x))]
    for name, q in QUANTILES.items():
        out[name] = np.quantile(v, q, axis=0).tolist()
    return out


def _image_stats(x: np.ndarray) -> dict[str, Any]:
    """(n, H, W, 3) uint8 -> per-channel stats from 256-bin histograms (exact, and fast)."""
    hist = np.stack([np.bincount(x[..., c].reshape(-1), minlength=256) for c in range(3)])  # (3, 256)
    levels = np.arange(256) / 255.0
    total = hist.sum(1)
    mean = (hist * levels).sum(1) / total
    std = np.sqrt(np.maximum((hist * levels**2).sum(1) / total - mean**2, 0.0))
    cdf = np.cumsum(hist, 1) / total[:, None]

    def shape(a) -> list:
        return np.asarray(a, dtype=np.float64).reshape(3, 1, 1).tolist()

    out = {
        "min": shape([levels[np.nonzero(h)[0][0]] for h in hist]),
        "max": shape([levels[np.nonzero(h)[0][-1]] for h in hist]),
        "mean": shape(mean),
        "std": shape(std),
        "count": [int(len(x))],
    }
    for name, q in QUANTILES.items():
        out[name] = shape([levels[np.searchsorted(c, q)] for c in cdf])
    return out


# ---- reading the layout ---------------------------------------------------------------------------------


def read_info(root: Path) -> dict[str, Any]:
    path = root / "meta" / "info.json"
    if not Path(root).is_dir():
        raise MissingFileError(
            f"{root} does not exist or is not a folder; give the root of a LeRobotDataset v3 (it holds meta/info.json)"
        )
    try:
        info = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise LeRobotFormatError(f"{path}: cannot read info.json ({e})") from e
    version = str(info.get("codebase_version", ""))
    if not version.startswith("v3."):
        raise LeRobotFormatError(
            f"{path}: codebase_version {version!r}; this reader reads LeRobotDataset v3 (convert older datasets "
            "with LeRobot's own converter first)"
        )
    for key in ("fps", "features", "total_episodes", "total_frames", "data_path"):
        if key not in info:
            raise LeRobotFormatError(f"{path}: missing {key!r}")
    return info


def read_episodes(root: Path) -> list[dict[str, Any]]:
    import pyarrow.parquet as pq

    files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    if not files:
        raise LeRobotFormatError(f"{root}: no meta/episodes/chunk-*/file-*.parquet")
    rows = []
    for f in files:
        rows.extend(pq.read_table(f).to_pylist())
    return sorted(rows, key=lambda r: r["episode_index"])


def video_keys(info: dict[str, Any]) -> list[str]:
    return [k for k, f in info["features"].items() if f.get("dtype") == "video"]


def image_keys(info: dict[str, Any]) -> list[str]:
    return [k for k, f in info["features"].items() if f.get("dtype") in ("video", "image")]


def data_file(root: Path, info: dict[str, Any], ep: dict[str, Any]) -> Path:
    return root / info["data_path"].format(chunk_index=ep["data/chunk_index"], file_index=ep["data/file_index"])


def video_file(root: Path, info: dict[str, Any], ep: dict[str, Any], key: str) -> Path:
    return root / info["video_path"].format(
        video_key=key, chunk_index=ep[f"videos/{key}/chunk_index"], file_index=ep[f"videos/{key}/file_index"]
    )


def lerobot_info(root: str | os.PathLike) -> dict[str, Any]:

    root = Path(root)
    info = read_info(root)
    episodes = read_episodes(root)
    stats_path = root / "meta" / "stats.json"
    stats = json.loads(stats_path.read_text()) if stats_path.exists() else {}
    return {
        "kind": "lerobot",
        "root": str(root),
        "codebase_version": info["codebase_version"],
        "robot": info.get("robot_type"),
        "fps": info["fps"],
        "obs_hz": info["fps"],
        "n_episodes": len(episodes),
        "n_steps": int(sum(e["length"] for e in episodes)),
        "cameras": image_keys(info),
        "features": {k: {"dtype": f["dtype"], "shape": f["shape"]} for k, f in info["features"].items()},
        "episodes": [{"id": str(e["episode_index"]), "length": int(e["length"])} for e in episodes],
        "stats": {k: v for k, v in stats.items() if not k.startswith(IMAGE_PREFIX)},
        "bytes": _folder_bytes(root),
    }


def validate_lerobot(root: str | os.PathLike, *, decode: bool = True) -> DatasetReport:
    """Layout, totals, contiguous indices and per-episode rows, timestamps, files present; with
    ``decode``, every video's frame count and size."""
    import pyarrow.parquet as pq

    root = Path(root)
    info = read_info(root)
    report = DatasetReport(root=root, cameras=image_keys(info))
    try:
        episodes = read_episodes(root)
    except LeRobotFormatError as e:
        report.add(root / "meta" / "episodes", None, str(e))
        return report
    report.n_episodes, report.n_steps = len(episodes), int(sum(e["length"] for e in episodes))
    meta = root / "meta"
    if not (meta / "tasks.parquet").exists():
        report.add(meta / "tasks.parquet", None, "missing (LeRobot needs it to load the dataset)")
    if info["total_episodes"] != len(episodes) or info["total_frames"] != report.n_steps:
        report.add(
            meta / "info.json",
            None,
            f"totals {info['total_episodes']}/{info['total_frames']} disagree with the episodes ({len(episodes)}/{report.n_steps})",
        )
    expect_from = 0
    fps = float(info["fps"])
    tables: dict[Path, Any] = {}
    frames_per_video: dict[Path, int] = {}
    for ep in episodes:
        key = f"episode {ep['episode_index']}"
        if ep["dataset_from_index"] != expect_from or ep["dataset_to_index"] - ep["dataset_from_index"] != ep["length"]:
            report.add(
                meta / "episodes",
                key,
                f"rows {ep['dataset_from_index']}:{ep['dataset_to_index']} are not contiguous from {expect_from} with length {ep['length']}",
            )
        expect_from = ep["dataset_to_index"]
        path = data_file(root, info, ep)
        if not path.exists():
            report.add(path, key, "data file missing")
            continue
        if path not in tables:
            tables[path] = pq.read_table(path)
        _check_rows(report, info, ep, tables[path], path, key, fps)
        for vk in video_keys(info):
            vpath = video_file(root, info, ep, vk)
            if not vpath.exists():
                report.add(vpath, key, f"video for {vk} missing")
                continue
            frames_per_video[vpath] = frames_per_video.get(vpath, 0) + int(ep["length"])
            t0, t1 = ep[f"videos/{vk}/from_timestamp"], ep[f"videos/{vk}/to_timestamp"]
            if abs((t1 - t0) - ep["length"] / fps) > 1.5 / fps:
                report.add(vpath, key, f"{vk}: {t0:.3f}..{t1:.3f} s does not span {ep['length']} frames at {fps:g} fps")
    if decode:
        from panoptes.interop.video import VideoReader

        for vpath, n in frames_per_video.items():
            reader = VideoReader(vpath)
            try:
                got = reader.count()
                key = vpath.parts[-3]
                shape = info["features"][key]["shape"][:2]
                if got < n:
                    report.add(vpath, None, f"{got} frames, the episodes need {n}")
                if list(reader.size) != list(shape):
                    report.add(vpath, None, f"frames are {reader.size}, info.json says {shape}")
            except Exception as e:  # a damaged file: PyAV's error types vary by FFmpeg version
                report.add(vpath, None, f"does not decode: {type(e).__name__}: {e}")
            finally:
                reader.close()
    return report


def _check_rows(report, info, ep, table, path, key, fps) -> None:
    names = set(table.column_names)
    wanted = [k for k, f in info["features"].items() if f.get("dtype") != "video"]
    missing = [k for k in wanted if k not in names]
    if missing:
        report.add(path, key, f"columns missing: {missing}")
        return
    index = np.asarray(table.column("index"))
    sel = np.nonzero((index >= ep["dataset_from_index"]) & (index < ep["dataset_to_index"]))[0]
    if len(sel) != ep["length"]:
        report.add(path, key, f"{len(sel)} rows with its indices, the episode has {ep['length']}")
        return
    frame = np.asarray(table.column("frame_index"))[sel]
    if not np.array_equal(frame, np.arange(ep["length"])):
        report.add(path, key, "frame_index is not 0..length-1")
    if not (np.asarray(table.column("episode_index"))[sel] == ep["episode_index"]).all():
        report.add(path, key, "episode_index differs from the episodes table")
    ts = np.asarray(table.column("timestamp"), np.float64)[sel]
    if np.abs(ts - frame / fps).max(initial=0) > 1e-4:
        report.add(path, key, "timestamps are not frame_index / fps (LeRobot's video lookup needs them within 1e-4 s)")
    for k in wanted:
        f = info["features"][k]
        if f["dtype"].startswith("float"):
            col = np.asarray(table.column(k).to_pylist(), dtype=np.float64)[sel]
            if not np.isfinite(col).all():
                report.add(path, key, f"{k} holds NaN or inf")


# ---- import -----------------------------------------------------------------------------------------------


def resolve_mapping(info: dict[str, Any], robot: RobotDescription, mapping: dict[str, Any] | None) -> dict[str, Any]:
    """Feature keys -> what panoptes needs; refuses cameras and joints the robot lacks, with the lists."""
    mapping = mapping or {}
    features = info["features"]
    cams = mapping.get("cameras") or {k: k.removeprefix(IMAGE_PREFIX) for k in image_keys(info)}
    unknown = sorted(f"{k} -> {v}" for k, v in cams.items() if v not in robot.camera_names)
    absent = sorted(k for k in cams if k not in features)
    if absent:
        raise LeRobotFormatError(f"the mapping names features the dataset lacks: {absent}; it has {sorted(features)}")
    if unknown:
        raise LeRobotFormatError(
            f"cameras the robot {robot.name!r} does not have: {unknown}. Its cameras: {robot.camera_names}. "
            'Give --mapping FILE with {"cameras": {"<feature>": "<camera>"}}'
        )
    if not cams:
        raise LeRobotFormatError("the dataset has no image or video features; panoptes needs cameras")
    out = {"cameras": cams}
    for role, default in (("state", STATE), ("action", "action")):
        key = mapping.get(role, default)
        if key not in features:
            raise LeRobotFormatError(f"no {role} feature {key!r}; features: {sorted(features)} (set it in --mapping)")
        f = features[key]
        names = f.get("names")
        names = names if isinstance(names, list) and all(isinstance(n, str) for n in names) else None
        if f["shape"] != [robot.n_joints] and list(f["shape"]) != [robot.n_joints]:
            raise LeRobotFormatError(f"{key} has shape {f['shape']}, robot {robot.name!r} has {robot.n_joints} joints")
        if names is not None and names != robot.joint_names:
            extra = [n for n in names if n not in robot.joint_names]
            raise LeRobotFormatError(
                f"{key} names joints {names}; robot {robot.name!r} has {robot.joint_names}"
                + (f" (unknown: {extra})" if extra else " (another order)")
            )
        out[role] = key
    valid = mapping.get("camera_valid", CAMERA_VALID)
    out["camera_valid"] = valid if valid in features else None
    return out


def import_lerobot(
    root: str | os.PathLike,
    out: str | os.PathLike,
    robot: RobotDescription,
    *,
    mapping: dict[str, Any] | None = None,
    jpeg_quality: int = 95,
    progress=None,
    log: Callable[[str], None] = lambda message: None,
) -> dict[str, Any]:
    """Every episode of ``root`` into ``out`` (those already there are skipped); ``log`` gets a line
    per episode. A SIGINT/SIGTERM keeps the committed episodes and says which."""
    import pyarrow.parquet as pq

    from panoptes.interop.video import VideoReader

    root = Path(root)
    info = read_info(root)
    m = resolve_mapping(info, robot, mapping)
    episodes = read_episodes(root)
    feature_keys = list(m["cameras"])
    cameras = [m["cameras"][k] for k in feature_keys]
    valid_names = info["features"][m["camera_valid"]].get("names") if m["camera_valid"] else None
    tasks = sorted({t for e in episodes for t in (e.get("tasks") or [])})
    writer = ShardWriter(
        out,
        robot=robot,
        cameras=cameras,
        obs_hz=float(info["fps"]),
        control_hz=float(info["fps"]),
        source=f"lerobot:{root.name}",
        task=tasks[0] if len(tasks) == 1 else None,
        jpeg_quality=jpeg_quality,
    )
    done = {e.id for e in writer.entries}
    readers: dict[Path, VideoReader] = {}
    tables: dict[Path, Any] = {}
    frames, imported = 0, []
    try:
        for ep in episodes:
            episode_id = str(ep.get("panoptes/episode_id") or f"lerobot-{int(ep['episode_index']):06d}")
            if episode_id in done:
                log(f"episode {ep['episode_index']} ({episode_id}): already imported, skipped")
                continue
            path = data_file(root, info, ep)
            if path not in tables:
                tables[path] = pq.read_table(path)
            rows = _episode_rows(
                tables[path],
                ep,
                [m["state"], m["action"], "timestamp"] + ([m["camera_valid"]] if m["camera_valid"] else []),
            )
            L = int(ep["length"])
            images = {}
            for key in feature_keys:
                images[key] = _episode_images(root, info, ep, key, tables[path], readers, L)
            with writer.episode(episode_id) as recorder:
                for i in range(L):
                    valid = _valid_flags(rows, m, valid_names, cameras, i)
                    t = float(rows["timestamp"][i])
                    step_frames = tuple(
                        Frame(camera=c, timestamp=t, image=images[k][i], valid=bool(valid[j]), seq=i)
                        for j, (k, c) in enumerate(zip(feature_keys, cameras))
                    )
                    recorder.add(
                        StepRecord(
                            episode_id=episode_id,
                            index=i,
                            timestamp=t,
                            frames=step_frames,
                            joints=np.asarray(rows[m["state"]][i], np.float64),
                            action=np.asarray(rows[m["action"]][i], np.float64),
                        )
                    )
                    if progress:
                        progress(1)
                recorder.commit(
                    info={"source": str(root), "lerobot_episode": int(ep["episode_index"]), "tasks": ep.get("tasks")}
                )
            frames += L
            imported.append(episode_id)
            log(f"episode {ep['episode_index']} ({episode_id}): imported, {L} steps")
    except signals.Interrupted as e:
        e.kept = [f"{len(imported)} episode(s) imported into {out} now ({', '.join(imported[-3:]) or 'none'}"
                  f"{', ...' if len(imported) > 3 else ''}), {len(done)} there before"]  # fmt: skip
        e.resume = f"panoptes data import lerobot {root} --out {out} (the same options; done episodes are skipped)"
        raise
    finally:
        for r in readers.values():
            r.close()
    return {"episodes": len(episodes), "frames": frames, "cameras": cameras}


def _episode_rows(table, ep, columns: list[str]) -> dict[str, np.ndarray]:
    index = np.asarray(table.column("index"))
    sel = np.nonzero((index >= ep["dataset_from_index"]) & (index < ep["dataset_to_index"]))[0]
    if len(sel) != ep["length"]:
        raise LeRobotFormatError(f"episode {ep['episode_index']}: {len(sel)} data rows, its length is {ep['length']}")
    order = sel[np.argsort(np.asarray(table.column("frame_index"))[sel])]
    return {c: np.asarray(table.column(c).take(order).to_pylist()) for c in columns}


def _episode_images(root, info, ep, key, table, readers, L) -> np.ndarray:
    if info["features"][key]["dtype"] == "video":
        from panoptes.interop.video import VideoReader

        path = video_file(root, info, ep, key)
        if path not in readers:
            readers[path] = VideoReader(path)
        return readers[path].read(float(ep[f"videos/{key}/from_timestamp"]), L)
    import cv2

    rows = _episode_rows(table, ep, [key])[key]
    out = []
    for cell in rows:
        data = cell["bytes"] if isinstance(cell, dict) else cell
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise LeRobotFormatError(f"episode {ep['episode_index']}: an image of {key} does not decode")
        out.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    return np.stack(out)


def _valid_flags(rows, m, valid_names, cameras, i) -> np.ndarray:
    if not m["camera_valid"]:
        return np.ones(len(cameras), bool)
    flags = np.asarray(rows[m["camera_valid"]][i], bool)
    if valid_names:
        return np.array([flags[valid_names.index(c)] if c in valid_names else True for c in cameras])
    return flags


def _folder_bytes(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())
