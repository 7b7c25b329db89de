"""The RoboPanoptes description: 9 joints, 21 body cameras and one external top-down camera.

Numbers from ../shared/docs/robot.md (joint table and camera table at the home pose, policy order).
"""

from __future__ import annotations

from panoptes.catalogue import robots
from panoptes.robot.description import Camera, Joint, RobotDescription

_ANCHOR0 = 0.0305
_SPACING = 0.0475
_N_JOINTS = 9

# Rotation rows for each camera orientation class at home (robot.md).
_R_TIP = ((-1, 0, 0), (0, 1, 0), (0, 0, -1))
_R_FRONT = ((0.0, 0.8870, -0.4617), (-1.0, 0.0, 0.0), (0.0, 0.4617, 0.8870))
_R_BACK = ((0.0, 0.8870, 0.4617), (-1.0, 0.0, 0.0), (0.0, -0.4617, 0.8870))
_R_LEFT = ((1.0, 0.0, 0.0), (0.0, 0.9241, 0.3822), (0.0, -0.3822, 0.9241))
_R_RIGHT = ((1.0, 0.0, 0.0), (0.0, 0.9241, -0.3822), (0.0, 0.3822, 0.9241))
_R_PX = ((0, 0, -1), (-1, 0, 0), (0, 1, 0))  # looks along +x
_R_NX = ((0, 0, 1), (1, 0, 0), (0, 1, 0))  # looks along -x
_R_NY = ((-1, 0, 0), (0, 0, 1), (0, 1, 0))  # looks along -y
_R_PY = ((1, 0, 0), (0, 0, -1), (0, 1, 0))  # looks along +y
_R_DOWN = ((1, 0, 0), (0, 1, 0), (0, 0, 1))  # external: optical axis -z (looks down)

_HEAD = 9  # the head module rides on joint8


def _body_camera_table() -> list[Camera]:
    rows: list[tuple[str, int, tuple[float, float, float], tuple]] = [
        ("head_tip", _HEAD, (-0.0020, 0.0, 0.4347), _R_TIP),
        ("head_front", _HEAD, (0.0181, -0.0085, 0.4300), _R_FRONT),
        ("head_back", _HEAD, (-0.0181, -0.0085, 0.4300), _R_BACK),
        ("head_left", _HEAD, (0.0086, -0.0180, 0.4300), _R_LEFT),
        ("head_right", _HEAD, (0.0086, 0.0180, 0.4300), _R_RIGHT),
    ]

    # Side cameras sit 0.0251 m above the joint they ride on, 0.0184 m off the centre line.
    def z(link: int) -> float:
        return round(_ANCHOR0 + _SPACING * (link - 1) + 0.0251, 4)

    for link, y in ((8, 0.0086), (6, -0.0086), (4, 0.0086), (2, -0.0086)):
        rows.append((f"link{link}_side1", link, (0.0184, y, z(link)), _R_PX))
    for link, y in ((8, 0.0086), (6, -0.0086), (4, 0.0086), (2, -0.0086)):
        rows.append((f"link{link}_side0", link, (-0.0184, y, z(link)), _R_NX))
    for link, x in ((7, -0.0086), (5, 0.0086), (3, -0.0086), (1, 0.0086)):
        rows.append((f"link{link}_side0", link, (x, -0.0184, z(link)), _R_NY))
    for link, x in ((7, -0.0086), (5, 0.0086), (3, -0.0086), (1, 0.0086)):
        rows.append((f"link{link}_side1", link, (x, 0.0184, z(link)), _R_PY))
    return [Camera(name=n, link=k, position=p, rotation=r, fovy_deg=50.0) for n, k, p, r in rows]


@robots.register("robopanoptes")
def robopanoptes() -> RobotDescription:
    joints = tuple(
        Joint(
            name=f"joint{i}",
            anchor=(0.0, 0.0, round(_ANCHOR0 + _SPACING * i, 4)),
            axis=(1.0, 0.0, 0.0) if i % 2 == 0 else (0.0, -1.0, 0.0),
        )
        for i in range(_N_JOINTS)
    )
    top_down = Camera(
        name="top_down", link=0, position=(0.0, 0.0, 1.10), rotation=_R_DOWN, fovy_deg=50.0, external=True
    )
    return RobotDescription(name="robopanoptes", joints=joints, cameras=(*_body_camera_table(), top_down))
