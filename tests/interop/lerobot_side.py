"""The LeRobot side of ``make interop-check``; runs in its own venv with ``lerobot`` from PyPI and
never imports panoptes.

    python lerobot_side.py load ROOT     # LeRobotDataset(repo_id, root=ROOT) loads a panoptes export
    python lerobot_side.py write ROOT    # LeRobot writes a small dataset for panoptes to import
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # a missing file must be an error, not a download

import numpy as np  # noqa: E402


def _dataset_class():
    try:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
    except ImportError:  # older layout
        from lerobot.common.datasets.lerobot_dataset import LeRobotDataset
    return LeRobotDataset


def load(root: Path) -> None:
    import pyarrow.parquet as pq

    LeRobotDataset = _dataset_class()
    # torchcodec needs system FFmpeg 4-7 libraries (docs/formats.md §3.7); PyAV carries its own.
    ds = LeRobotDataset("panoptes/export", root=root, video_backend=os.environ.get("LEROBOT_VIDEO_BACKEND", "pyav"))
    info = json.loads((root / "meta/info.json").read_text())
    assert len(ds) == info["total_frames"], (len(ds), info["total_frames"])
    assert ds.num_episodes == info["total_episodes"], (ds.num_episodes, info["total_episodes"])
    table = pq.read_table(root / "data/chunk-000/file-000.parquet")
    state = np.asarray(table.column("observation.state").to_pylist(), np.float32)
    cams = [k for k, f in info["features"].items() if f["dtype"] == "video"]
    for i in (0, len(ds) // 2, len(ds) - 1):
        item = ds[i]
        assert np.array_equal(item["observation.state"].numpy(), state[i]), i
        for c in cams:
            img = item[c]
            h, w = info["features"][c]["shape"][:2]
            assert tuple(img.shape) == (3, h, w), (c, tuple(img.shape))
            assert 0.0 <= float(img.min()) and float(img.max()) <= 1.0
        assert isinstance(item["task"], str)
    print(f"LeRobot loaded {root}: {len(ds)} frames, {ds.num_episodes} episodes, cameras {cams}")


def write(root: Path) -> None:
    LeRobotDataset = _dataset_class()
    joints = [f"joint{i}" for i in range(9)]
    cams = ["head_tip", "link8_side1"]
    features = {
        "observation.state": {"dtype": "float32", "shape": (9,), "names": joints},
        "action": {"dtype": "float32", "shape": (9,), "names": joints},
        **{
            f"observation.images.{c}": {
                "dtype": "video",
                "shape": (32, 32, 3),
                "names": ["height", "width", "channels"],
            }
            for c in cams
        },
    }
    ds = LeRobotDataset.create("panoptes/written-by-lerobot", fps=10, features=features, root=root, use_videos=True)
    rng = np.random.default_rng(0)
    for length in (12, 8):
        for t in range(length):
            q = (np.sin(0.3 * t + np.arange(9)) * 0.5).astype(np.float32)
            frame = {"observation.state": q, "action": q + np.float32(0.01), "task": "sweep"}
            for k, c in enumerate(cams):
                img = np.zeros((32, 32, 3), np.uint8)
                img[..., k] = 40 + 10 * t
                img[: 4 + t, :, 2] = rng.integers(0, 255)
                frame[f"observation.images.{c}"] = img
            ds.add_frame(frame)
        ds.save_episode()
    if hasattr(ds, "finalize"):
        ds.finalize()
    np.save(
        root.parent / "expected_state.npy",
        np.concatenate(
            [[(np.sin(0.3 * t + np.arange(9)) * 0.5).astype(np.float32) for t in range(n)] for n in (12, 8)]
        ),
    )
    print(f"LeRobot wrote {root}")


if __name__ == "__main__":
    {"load": load, "write": write}[sys.argv[1]](Path(sys.argv[2]))
