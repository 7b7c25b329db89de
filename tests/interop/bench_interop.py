"""Figures for the interop work (a command, not a test): JSON lines on stdout.

    PYTHONPATH=src:tests python tests/interop/bench_interop.py [--frames 60] [--sim-seconds 4]

1. ``import robopanoptes-zarr`` throughput at the release's geometry (21 cameras, 224x224 JPEG XL,
   30 Hz), written from docs/formats.md by tests/release_fixtures.py; frames/s of imported steps, at 30 Hz
   (every step) and resampled to 10 Hz; and the pose disagreement on that fixture.
2. LeRobot round trip PSNR on simulator-rendered frames (``sim collect``, 21 cameras), at the
   export's default quality (H.264, crf 18), against the frames in the source shards.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np


def load() -> list[float]:
    return [float(x) for x in Path("/proc/loadavg").read_text().split()[:3]]


def bench_zarr(tmp: Path, frames: int) -> None:
    from panoptes.interop.robopanoptes_zarr import ImportSettings, import_release_dataset
    from panoptes.robot import get_robot
    from release_fixtures import make_release_episodes, write_release_zarr

    robot = get_robot("robopanoptes")
    t0 = time.perf_counter()
    eps = make_release_episodes(robot, [frames // 2, frames - frames // 2], image_size=224, seed=0)
    src = write_release_zarr(tmp / "sweep.zarr.zip", eps)
    made = time.perf_counter() - t0
    for hz in (30.0, 10.0):
        report = import_release_dataset(src, tmp / f"out{hz:g}", robot, ImportSettings(obs_hz=hz), log=lambda m: None)
        worst_p = max(e.position_error for e in report.episodes)
        worst_r = max(e.rotation_error_deg for e in report.episodes)
        print(json.dumps({
            "bench": "import robopanoptes-zarr", "cameras": 21, "image": "224x224 JPEG XL q99", "source_hz": 30,
            "obs_hz": hz, "frames_written": report.frames_written, "seconds": round(report.seconds, 2),
            "frames_per_s": round(report.frames_written / report.seconds, 2),
            "images_per_s": round(21 * report.frames_written / report.seconds, 1),
            "worst_pose_error_m": worst_p, "worst_rotation_error_deg": worst_r,
            "fixture_seconds": round(made, 1), "loadavg": load(),
        }), flush=True)  # fmt: skip


def bench_lerobot(tmp: Path, seconds: float) -> None:
    from panoptes.data.reader import episode_sources, iter_step_chunks
    from panoptes.interop.lerobot import import_lerobot
    from panoptes.interop.lerobot_export import export_lerobot
    from panoptes.robot import get_robot
    from panoptes.sim.collect import CollectConfig, collect

    robot = get_robot("robopanoptes")
    collect(CollectConfig(task="sweep-easy", episodes=1, out=str(tmp / "sim"), width=96, height=96,
                          task_overrides={"episode_seconds": seconds}, progress=False))  # fmt: skip
    t0 = time.perf_counter()
    exp = export_lerobot(tmp / "sim", tmp / "lerobot")
    t1 = time.perf_counter()
    import_lerobot(tmp / "lerobot", tmp / "back", robot)
    t2 = time.perf_counter()

    def images(root):
        out = []
        for s in episode_sources(root):
            for c in iter_step_chunks(s, s.recorded_cameras, decode_batch=16):
                out.extend(c.images)
        return np.stack(out).astype(np.float64)

    a, b = images(tmp / "sim"), images(tmp / "back")
    per_frame = 10 * np.log10(255.0**2 / np.maximum(((a - b) ** 2).mean(axis=(2, 3, 4)), 1e-12))  # (T, N)
    mse = ((a - b) ** 2).mean()
    size = sum(p.stat().st_size for p in (tmp / "lerobot" / "videos").rglob("*.mp4"))
    print(json.dumps({
        "bench": "lerobot round trip", "source": "sim collect sweep-easy, 96x96, 21 cameras + top-down",
        "frames": exp["frames"], "cameras": len(exp["cameras"]), "codec": "h264 crf 18",
        "psnr_db": round(float(10 * np.log10(255.0**2 / mse)), 2),
        "psnr_db_worst_frame": round(float(per_frame.min()), 2),
        "export_frames_per_s": round(exp["frames"] / (t1 - t0), 2), "import_frames_per_s": round(exp["frames"] / (t2 - t1), 2),
        "video_bytes": size, "loadavg": load(),
    }), flush=True)  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--sim-seconds", type=float, default=4.0)
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    with tempfile.TemporaryDirectory() as d:
        bench_zarr(Path(d), args.frames)
        bench_lerobot(Path(d), args.sim_seconds)


if __name__ == "__main__":
    main()
