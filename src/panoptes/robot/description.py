"""The robot description: the one source of truth for a robot's geometry.

Everything is stated at the home pose (all joints 0 rad), in the base frame: each revolute joint by
its anchor point and axis, each body camera by the link it rides on and its home frame. Forward
kinematics, the URDF (for pytorch-kinematics) and the MJCF (for the simulator) are all generated from
this; nothing downstream restates the geometry.

Camera frames follow MuJoCo's convention: the optical axis is the frame's -z, image up is +y.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field

import numpy as np


def _vec(v, n: int, what: str) -> tuple[float, ...]:
    t = tuple(float(x) for x in v)
    if len(t) != n or not all(np.isfinite(t)):
        raise ValueError(f"{what} must be {n} finite numbers, got {v!r}")
    return t


@dataclass(frozen=True, kw_only=True)
class Joint:
    """A revolute joint at the home pose. Link k+1 hangs on joint k."""

    name: str
    anchor: tuple[float, float, float]  # a point on the axis, base frame, metres
    axis: tuple[float, float, float]  # unit axis, base frame; positive angle is right-handed
    lower: float = -np.pi / 2  # model radians
    upper: float = np.pi / 2

    def __post_init__(self) -> None:
        object.__setattr__(self, "anchor", _vec(self.anchor, 3, f"joint {self.name} anchor"))
        axis = np.asarray(_vec(self.axis, 3, f"joint {self.name} axis"))
        if abs(np.linalg.norm(axis) - 1.0) > 1e-6:
            raise ValueError(f"joint {self.name} axis must be a unit vector, got {self.axis!r}")
        if not self.lower < self.upper:
            raise ValueError(f"joint {self.name}: lower {self.lower} must be below upper {self.upper}")


@dataclass(frozen=True, kw_only=True)
class Camera:
    """A camera. ``link`` is the index of the link it rides on: 0 is the fixed base (static
    cameras and external ones), link K moves with joints 0..K-1."""

    name: str
    link: int
    position: tuple[float, float, float]  # home pose, base frame, metres
    rotation: tuple[tuple[float, float, float], ...]  # 3x3, rows; columns are the camera's x, y, z
    fovy_deg: float = 50.0
    external: bool = False  # mounted in the world, not on the robot

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", _vec(self.position, 3, f"camera {self.name} position"))
        R = np.asarray(self.rotation, dtype=float)
        if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-3) or np.linalg.det(R) < 0:
            raise ValueError(f"camera {self.name} rotation must be a proper 3x3 rotation, got {self.rotation!r}")
        # Re-orthonormalise the 4-decimal table values so downstream maths is exact.
        u, _, vt = np.linalg.svd(R)
        R = u @ vt
        object.__setattr__(self, "rotation", tuple(tuple(float(x) for x in row) for row in R))
        if not 0 < self.fovy_deg < 180:
            raise ValueError(f"camera {self.name} fovy_deg must be in (0, 180), got {self.fovy_deg}")

    @property
    def rotation_matrix(self) -> np.ndarray:
        return np.asarray(self.rotation)

    @property
    def optical_axis(self) -> np.ndarray:
        return -self.rotation_matrix[:, 2]


@dataclass(frozen=True, kw_only=True)
class LinkGeometry:
    """Collision/visual size of the body modules (boxes along the chain)."""

    width: float = 0.034  # across the joint axis, metres
    depth: float = 0.026
    length: float = 0.0475
    mass: float = 0.045  # servo (23 g) + shell + cameras


@dataclass(frozen=True, kw_only=True)
class RobotDescription:
    name: str
    joints: tuple[Joint, ...]
    cameras: tuple[Camera, ...]  # every camera, body cameras in policy order first, then external
    tip_offset: float = 0.03  # head length past the last joint
    links: LinkGeometry = field(default_factory=LinkGeometry)

    def __post_init__(self) -> None:
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise ValueError(f"camera names must be unique, got {names}")
        for c in self.cameras:
            if not 0 <= c.link <= self.n_joints:
                raise ValueError(f"camera {c.name} rides on link {c.link}; links are 0..{self.n_joints}")

    @property
    def n_joints(self) -> int:
        return len(self.joints)

    @property
    def joint_names(self) -> list[str]:
        return [j.name for j in self.joints]

    @property
    def body_cameras(self) -> tuple[Camera, ...]:
        return tuple(c for c in self.cameras if not c.external)

    @property
    def external_cameras(self) -> tuple[Camera, ...]:
        return tuple(c for c in self.cameras if c.external)

    @property
    def camera_names(self) -> list[str]:
        return [c.name for c in self.cameras]

    def camera(self, name: str) -> Camera:
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(f"robot {self.name!r} has no camera {name!r}; cameras: {', '.join(self.camera_names)}")

    @property
    def joint_limits(self) -> np.ndarray:
        """(J, 2) lower/upper in model radians."""
        return np.array([[j.lower, j.upper] for j in self.joints])

    @property
    def description_id(self) -> str:
        """A stable id: name plus a hash of the geometry. Checkpoints and datasets carry it."""
        blob = json.dumps(asdict(self), sort_keys=True).encode()
        return f"{self.name}-{hashlib.sha256(blob).hexdigest()[:12]}"
