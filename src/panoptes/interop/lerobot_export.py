"""Write a panoptes dataset as a LeRobotDataset v3.0 (docs/formats.md §3).

Features: ``observation.state`` and ``action`` (float32, the joints in model radians, named by the
robot's joints), ``observation.camera_pose`` (float32, N_cam x 9: position and the column-major 6-D
rotation of each camera, from forward kinematics, named ``<camera>.<px|py|pz|r00|r10|r20|r01|r11|r21>``),
``observation.camera_valid`` (bool, per camera: False where the camera failed), and one video feature
``observation.images.<camera>`` per camera (one MP4 per camera holding every episode), plus LeRobot's
automatic ``timestamp``, ``frame_index``, ``episode_index``, ``index`` and ``task_index``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from panoptes.data.reader import episode_sources, iter_step_chunks
from panoptes.data.writer import read_manifest
from panoptes.errors import DataError, PathExistsError
from panoptes.interop.lerobot import (
    CAMERA_POSE,
    CAMERA_VALID,
    CHUNKS_SIZE,
    CODEBASE_VERSION,
    DATA_PATH,
    IMAGE_PREFIX,
    POSE_FIELDS,
    STATE,
    VIDEO_PATH,
    feature_stats,
)
from panoptes.interop.video import VideoWriter
from panoptes.robot.kinematics import CameraKinematics
from panoptes.robot.registry import get_robot


def _default_features() -> dict[str, Any]:
    return {
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }


def export_lerobot(
    root: str | os.PathLike,
    out: str | os.PathLike,
    *,
    repo_id: str | None = None,
    codec: str = "h264",
    crf: int | None = None,
    progress: Callable[[int], None] | None = None,
) -> dict[str, Any]:
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    root, out = Path(root), Path(out)
    if out.exists():
        raise PathExistsError(f"{out} exists; LeRobotDataset roots must be new folders", hint="choose another --out")
    manifest = read_manifest(root)
    fps = float(manifest.get("obs_hz") or 0)
    if fps <= 0 or abs(fps - round(fps)) > 1e-9:
        raise DataError(f"{root}: obs_hz {fps} is not a positive whole number; LeRobotDataset needs an integer fps")
    fps_i = int(round(fps))
    robot = get_robot(manifest["robot"])
    cameras, joint_names = list(manifest["cameras"]), list(manifest["joint_names"])
    kinematics = CameraKinematics(robot, cameras)
    task = manifest.get("task") or "unknown"
    sources = episode_sources(root, manifest)
    out.mkdir(parents=True)
    data_file = out / DATA_PATH.format(chunk_index=0, file_index=0)
    data_file.parent.mkdir(parents=True)
    writers: dict[str, VideoWriter] = {}
    pq_writer = None
    episodes, columns = [], {k: [] for k in (STATE, "action", CAMERA_POSE, CAMERA_VALID)}
    image_samples: dict[str, list[np.ndarray]] = {c: [] for c in cameras}
    hw = None
    index = 0
    try:
        for e, src in enumerate(sources):
            rows: dict[str, list] = {k: [] for k in (STATE, "action", CAMERA_VALID)}
            keep = set(_subsample(src.length).tolist())  # frames kept for the image statistics
            ep_images: dict[str, list[np.ndarray]] = {c: [] for c in cameras}
            for chunk in iter_step_chunks(src, cameras, decode_batch=8):
                for i in range(len(chunk)):
                    imgs = chunk.images[i]  # (N, H, W, 3) RGB
                    if hw is None:
                        hw = imgs.shape[1:3]
                        for c in cameras:
                            path = out / VIDEO_PATH.format(video_key=IMAGE_PREFIX + c, chunk_index=0, file_index=0)
                            writers[c] = VideoWriter(path, fps_i, hw[1], hw[0], codec=codec, crf=crf)
                    for k, c in enumerate(cameras):
                        writers[c].add(imgs[k])
                        if int(chunk.indices[i]) in keep:
                            ep_images[c].append(imgs[k])
                    rows[STATE].append(chunk.joints[i])
                    rows["action"].append(chunk.action[i])
                    rows[CAMERA_VALID].append(chunk.camera_valid[i])
                    if progress:
                        progress(1)
            L = len(rows[STATE])
            state = np.asarray(rows[STATE], np.float32)
            with torch.no_grad():
                pose = kinematics(torch.from_numpy(state.astype(np.float64))).reshape(L, -1).numpy().astype(np.float32)
            table = {
                STATE: state,
                "action": np.asarray(rows["action"], np.float32),
                CAMERA_POSE: pose,
                CAMERA_VALID: np.asarray(rows[CAMERA_VALID], bool),
                "timestamp": (np.arange(L) / fps).astype(np.float32),
                "frame_index": np.arange(L, dtype=np.int64),
                "episode_index": np.full(L, e, np.int64),
                "index": np.arange(index, index + L, dtype=np.int64),
                "task_index": np.zeros(L, np.int64),
            }
            arrow = pa.table({k: _arrow_column(v) for k, v in table.items()})
            if pq_writer is None:
                pq_writer = pq.ParquetWriter(data_file, arrow.schema, compression="snappy")
            pq_writer.write_table(arrow)  # one row group per episode
            for k in columns:
                columns[k].append(table[k])
            sampled = {c: np.stack(ep_images[c]) for c in cameras}
            for c in cameras:
                image_samples[c].append(sampled[c])
            episodes.append(_episode_row(e, src.episode_id, L, index, fps, table, sampled, task))
            index += L
    finally:
        if pq_writer is not None:
            pq_writer.close()
        for w in writers.values():
            w.close()
    if not episodes:
        raise DataError(f"{root} has no episodes to export")

    features = {
        STATE: {"dtype": "float32", "shape": [len(joint_names)], "names": joint_names},
        "action": {"dtype": "float32", "shape": [len(joint_names)], "names": joint_names},
        CAMERA_POSE: {
            "dtype": "float32",
            "shape": [9 * len(cameras)],
            "names": [f"{c}.{f}" for c in cameras for f in POSE_FIELDS],
        },
        CAMERA_VALID: {"dtype": "bool", "shape": [len(cameras)], "names": cameras},
    }
    for c in cameras:
        w = writers[c]
        features[IMAGE_PREFIX + c] = {
            "dtype": "video",
            "shape": [int(hw[0]), int(hw[1]), 3],
            "names": ["height", "width", "channels"],
            "info": {
                "video.height": int(hw[0]),
                "video.width": int(hw[1]),
                "video.codec": "h264" if codec == "h264" else "av1",
                "video.pix_fmt": "yuv420p",
                "video.is_depth_map": False,
                "video.fps": fps_i,
                "video.channels": 3,
                "has_audio": False,
            },
        }
        assert w.n_frames == index
    features |= _default_features()
    meta = out / "meta"
    (meta / "episodes" / "chunk-000").mkdir(parents=True)
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": manifest["robot"],
        "total_episodes": len(episodes),
        "total_frames": index,
        "total_tasks": 1,
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": fps_i,
        "splits": {"train": f"0:{len(episodes)}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH,
        "features": features,
    }
    (meta / "info.json").write_text(json.dumps(info, indent=4))
    pd.DataFrame({"task_index": [0]}, index=pd.Index([task], name="task")).to_parquet(meta / "tasks.parquet")
    pq.write_table(pa.Table.from_pylist(episodes), meta / "episodes" / "chunk-000" / "file-000.parquet")
    stats = {k: feature_stats(np.concatenate(v)) for k, v in columns.items()}
    stats |= {IMAGE_PREFIX + c: feature_stats(np.concatenate(image_samples[c]), image=True) for c in cameras}
    all_rows = {"timestamp": [], "frame_index": [], "episode_index": [], "index": [], "task_index": []}
    for ep in episodes:
        L, start = ep["length"], ep["dataset_from_index"]
        all_rows["timestamp"].append(np.arange(L) / fps)
        all_rows["frame_index"].append(np.arange(L))
        all_rows["episode_index"].append(np.full(L, ep["episode_index"]))
        all_rows["index"].append(np.arange(start, start + L))
        all_rows["task_index"].append(np.zeros(L))
    stats |= {k: feature_stats(np.concatenate(v)[:, None].astype(np.float64)) for k, v in all_rows.items()}
    (meta / "stats.json").write_text(json.dumps(stats, indent=1))
    return {
        "episodes": len(episodes),
        "frames": index,
        "fps": fps_i,
        "cameras": cameras,
        "repo_id": repo_id or f"local/{out.name}",
    }


def _arrow_column(values: np.ndarray):
    import pyarrow as pa

    if values.ndim == 1:
        return pa.array(values)
    flat = pa.array(values.reshape(-1))
    return pa.FixedSizeListArray.from_arrays(flat, values.shape[1])


def _subsample(L: int) -> np.ndarray:
    """LeRobot's image-stats subsample: every frame below 100, else about max(100, L^0.75) evenly spaced."""
    if L < 100:
        return np.arange(L)
    n = int(max(100, L**0.75))
    return np.linspace(0, L - 1, n).round().astype(int)


def _episode_row(e: int, episode_id: str, L: int, start: int, fps: float, table, images, task: str) -> dict[str, Any]:
    from_t = start / fps
    row: dict[str, Any] = {
        "episode_index": e,
        "tasks": [task],
        "length": L,
        "data/chunk_index": 0,
        "data/file_index": 0,
        "dataset_from_index": start,
        "dataset_to_index": start + L,
    }
    for c in images:
        key = IMAGE_PREFIX + c
        row |= {f"videos/{key}/chunk_index": 0, f"videos/{key}/file_index": 0}
        row |= {f"videos/{key}/from_timestamp": from_t, f"videos/{key}/to_timestamp": from_t + L / fps}
    for k, v in table.items():
        v = v if v.ndim == 2 else v[:, None]
        for stat, value in feature_stats(v.astype(np.float64)).items():
            row[f"stats/{k}/{stat}"] = value
    for c, imgs in images.items():
        for stat, value in feature_stats(imgs, image=True).items():
            row[f"stats/{IMAGE_PREFIX + c}/{stat}"] = value
    row |= {"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0, "panoptes/episode_id": episode_id}
    return row
