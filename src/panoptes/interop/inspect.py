"""What is in a dataset folder: panoptes shards or a LeRobotDataset v3, summarised the same way."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from panoptes.data.writer import MANIFEST, read_manifest
from panoptes.errors import DataError, MissingFileError


def dataset_kind(root: str | os.PathLike) -> str:
    """``"panoptes"`` (manifest.json) or ``"lerobot"`` (meta/info.json); anything else raises."""
    root = Path(root)
    if (root / MANIFEST).exists():
        return "panoptes"
    if (root / "meta" / "info.json").exists():
        return "lerobot"
    if not root.exists():
        raise MissingFileError(f"{root} does not exist")
    if not root.is_dir():
        raise DataError(f"{root} is a file; give a dataset folder")
    raise DataError(
        f"{root} is neither a panoptes dataset (no {MANIFEST}) nor a LeRobotDataset v3 (no meta/info.json)",
        hint="import outside data first (panoptes data import --help), or give the folder `panoptes sim collect` wrote",
    )


def folder_bytes(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())


def dataset_info(root: str | os.PathLike) -> dict[str, Any]:
    """Episodes (id, length, split), steps, cameras, rates, statistics and size on disk."""
    root = Path(root)
    if dataset_kind(root) == "lerobot":
        from panoptes.interop.lerobot import lerobot_info

        return lerobot_info(root)
    m = read_manifest(root)
    return {
        "kind": "panoptes",
        "root": str(root),
        "robot": m.get("robot"),
        "description_id": m.get("description_id"),
        "source": m.get("source"),
        "task": m.get("task"),
        "n_episodes": m["n_episodes"],
        "n_steps": m["n_steps"],
        "cameras": m["cameras"],
        "joint_names": m["joint_names"],
        "obs_hz": m.get("obs_hz"),
        "control_hz": m.get("control_hz"),
        "splits": {k: len(v) for k, v in m["splits"].items()},
        "episodes": [{"id": e["id"], "length": e["length"], "split": e["split"]} for e in m["episodes"]],
        "stats": m.get("stats", {}),
        "bytes": folder_bytes(root),
    }


def format_info(info: dict[str, Any]) -> str:
    """The human-readable form of ``dataset_info``."""
    lines = [f"{info['root']}  ({info['kind']})"]
    for key in ("robot", "description_id", "source", "task", "obs_hz", "control_hz", "fps", "codebase_version"):
        if info.get(key) is not None:
            lines.append(f"  {key}: {info[key]}")
    lengths = [e["length"] for e in info["episodes"]]
    span = f" (length {min(lengths)}..{max(lengths)}, mean {sum(lengths) / len(lengths):.1f})" if lengths else ""
    lines.append(f"  episodes: {info['n_episodes']}{span}; steps: {info['n_steps']}")
    if "splits" in info:
        lines.append(f"  splits: {json.dumps(info['splits'])}")
    lines.append(f"  cameras ({len(info['cameras'])}): {', '.join(info['cameras'])}")
    lines.append(f"  size: {info['bytes'] / 1e6:.2f} MB")
    for name, st in info.get("stats", {}).items():
        parts = ", ".join(f"{k} {_short(v)}" for k, v in st.items() if k in ("min", "max", "mean", "std"))
        lines.append(f"  stats {name}: {parts}")
    for e in info["episodes"][:50]:
        lines.append(f"    {e['id']}: {e['length']} steps" + (f" ({e['split']})" if e.get("split") else ""))
    if len(info["episodes"]) > 50:
        lines.append(f"    ... and {len(info['episodes']) - 50} more (--json lists all)")
    return "\n".join(lines)


def _short(v: Any) -> str:
    if isinstance(v, list) and v and isinstance(v[0], (int, float)):
        return "[" + ", ".join(f"{x:.3g}" for x in v) + "]"
    return json.dumps(v)[:80]
