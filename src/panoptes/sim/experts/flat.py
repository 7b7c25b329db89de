"""Joint angles for the snake lying on the table: the posture the sweeping and stowing experts use.

With joint0 at -90 degrees (side +1) the body lies towards +y, joint1 becomes a vertical yaw axis
and sets the heading of the rest of the body; the other odd joints bend it within the table plane
(``curl``) and the even joints lift it out of the plane (``lift``). Side -1 (joint0 at +90 degrees)
is the mirror image towards -y. Together they cover every heading; at headings 0 and pi both sides
give the same straight posture, so the body can roll from one side to the other in place.
"""

from __future__ import annotations

import numpy as np

HALF_PI = np.pi / 2
FLAT_J0 = 1.5608  # just inside the limit; gravity rests the body flat at the limit


def wrap(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


def side_for(theta: float) -> int:
    """The side whose joint1 range covers heading theta (radians, world frame)."""
    return 1 if 0.0 <= (theta % (2 * np.pi)) <= np.pi else -1


def flat_pose(
    side: int, theta: float, curl=(0.0, 0.0, 0.0), lift=(0.0, 0.0, 0.0, 0.0), n_joints: int = 9
) -> np.ndarray:
    """Targets for the body lying flat with heading ``theta`` after joint1.

    ``curl`` bends joints 3, 5, 7 (positive = counter-clockwise seen from above) and ``lift`` raises
    joints 2, 4, 6, 8 (positive = up).
    """
    if side not in (1, -1):
        raise ValueError(f"side must be +1 or -1, got {side}")
    q = np.zeros(n_joints)
    q[0] = -side * FLAT_J0
    th = theta % (2 * np.pi)
    if side == 1:
        q1 = th - HALF_PI
    else:
        q1 = 3 * HALF_PI - th
    q[1] = float(np.clip(wrap(q1), -HALF_PI, HALF_PI))
    odd = [j for j in range(3, n_joints, 2)]
    even = [j for j in range(2, n_joints, 2)]
    for j, c in zip(odd, curl):
        q[j] = side * c
    for j, lv in zip(even, lift):
        q[j] = side * lv
    return np.clip(q, -HALF_PI, HALF_PI)
