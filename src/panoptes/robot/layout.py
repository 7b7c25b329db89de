"""Robot layouts as data: a YAML file is a ``RobotDescription``.

A layout file holds ``name``, optional ``tip_offset`` and ``links`` (``LinkGeometry``), optional named
``rotations`` (3x3, rows), ``joints`` (``name``, ``anchor``, ``axis``, optional ``lower``/``upper``) and
``cameras`` (``name``, ``link``, ``position``, ``rotation``: a name from ``rotations`` or a 3x3,
optional ``fovy_deg``, ``external``), all at the home pose in the base frame. Another joint count or
camera placement is a new file, with no new code: ``get_robot("path/to/layout.yaml")`` loads one by
path, and ``register_layout`` (or an entry point in ``panoptes.robots`` pointing at
``layout_factory(path)``) registers one by name. RoboPanoptes is ``layouts/robopanoptes.yaml``.
Unknown keys raise with the valid ones listed, naming the file.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import yaml

from panoptes.catalogue import robots
from panoptes.errors import MissingFileError
from panoptes.robot.description import Camera, Joint, LinkGeometry, RobotDescription

LAYOUTS = Path(__file__).resolve().parent / "layouts"
LAYOUT_SUFFIXES = (".yaml", ".yml")
_TOP = {"name", "tip_offset", "links", "rotations", "joints", "cameras"}
_JOINT = {"name", "anchor", "axis", "lower", "upper"}
_CAMERA = {"name", "link", "position", "rotation", "fovy_deg", "external"}
_LINKS = {"width", "depth", "length", "mass"}


def is_layout_path(name: str) -> bool:
    """Whether a robot name given in a config is a layout file path rather than a registered name."""
    return str(name).endswith(LAYOUT_SUFFIXES)


def _keys(data: Any, allowed: set[str], where: str, required: tuple[str, ...] = ()) -> dict[str, Any]:
    if not isinstance(data, dict):
        raise ValueError(f"{where} must be a mapping, got {data!r}")
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise ValueError(f"unknown key(s) {unknown} in {where}; valid keys: {sorted(allowed)}")
    missing = [k for k in required if k not in data]
    if missing:
        raise ValueError(f"{where} lacks {missing}")
    return data


def description_from_dict(data: dict[str, Any], source: str = "layout") -> RobotDescription:
    """The description a layout mapping states (see the module docs); errors name ``source``."""
    top = _keys(data, _TOP, source, ("name", "joints", "cameras"))
    rotations = top.get("rotations") or {}
    if not isinstance(rotations, dict):
        raise ValueError(f"{source}: rotations must map names to 3x3 rows, got {rotations!r}")
    joints = []
    for i, j in enumerate(top["joints"] or []):
        j = _keys(j, _JOINT, f"{source}: joints[{i}]", ("name", "anchor", "axis"))
        joints.append(Joint(**{k: tuple(v) if isinstance(v, list) else v for k, v in j.items()}))
    cameras = []
    for i, c in enumerate(top["cameras"] or []):
        c = dict(_keys(c, _CAMERA, f"{source}: cameras[{i}]", ("name", "link", "position", "rotation")))
        rotation = c["rotation"]
        if isinstance(rotation, str):
            if rotation not in rotations:
                raise ValueError(
                    f"{source}: camera {c['name']!r} names rotation {rotation!r}; defined: {sorted(rotations)}"
                )
            rotation = rotations[rotation]
        c["rotation"] = tuple(tuple(row) for row in rotation)
        c["position"] = tuple(c["position"])
        cameras.append(Camera(**c))
    extra: dict[str, Any] = {}
    if "tip_offset" in top:
        extra["tip_offset"] = float(top["tip_offset"])
    if "links" in top:
        extra["links"] = LinkGeometry(**_keys(top["links"], _LINKS, f"{source}: links"))
    if not joints or not cameras:
        raise ValueError(f"{source}: a layout needs at least one joint and one camera")
    return RobotDescription(name=str(top["name"]), joints=tuple(joints), cameras=tuple(cameras), **extra)


def load_description(path: str | Path) -> RobotDescription:
    """A ``RobotDescription`` from a layout file."""
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(
            f"robot layout {path} does not exist; give a layout file (.yaml) or a registered robot name "
            f"({', '.join(robots.names())})"
        )
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise ValueError(f"robot layout {path} is not valid YAML: {e}") from e
    try:
        return description_from_dict(data, str(path))
    except TypeError as e:  # a value of the wrong kind reaching a dataclass
        raise ValueError(f"robot layout {path}: {e}") from e


def layout_factory(path: str | Path) -> Callable[[], RobotDescription]:
    """A ``catalogue.robots`` entry that loads ``path`` on each look-up (what plugins register)."""

    def factory() -> RobotDescription:
        return load_description(path)

    factory.__qualname__ = f"layout_factory({str(path)!r})"
    return factory


def register_layout(name: str, path: str | Path) -> None:
    """Register a layout file under ``name``; a duplicate name raises."""
    robots.add(name, layout_factory(Path(path).resolve()))
