"""``panoptes fk``: camera poses for given joint angles (a debugging aid, and a checked contract)."""

from __future__ import annotations

import argparse
import json

from panoptes.errors import ConfigError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fk", help="camera poses in the base frame for joint angles (model radians)")
    p.add_argument(
        "--joints",
        required=True,
        help="comma-separated joint angles J0,J1,... in model radians (negative values are fine: --joints -0.5,0,...)",
    )
    p.add_argument("--robot", default="robopanoptes", help="robot name (see `panoptes list`)")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=run)


def parse_joints(text: str, n: int) -> list[float]:
    try:
        values = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ConfigError(f"--joints must be {n} comma-separated numbers, got {text!r}") from None
    if len(values) != n:
        raise ConfigError(f"--joints needs {n} values for this robot, got {len(values)}: {text!r}")
    return values


def run(args: argparse.Namespace) -> int:
    import torch

    from panoptes.robot import get_robot
    from panoptes.robot.kinematics import CameraKinematics

    robot = get_robot(args.robot)
    q = parse_joints(args.joints, robot.n_joints)
    for j, v in zip(robot.joints, q):
        if not j.lower - 1e-9 <= v <= j.upper + 1e-9:
            raise ConfigError(f"{j.name}={v} is outside its range [{j.lower:.4f}, {j.upper:.4f}] rad")
    cameras = [c.name for c in robot.body_cameras]  # policy order
    fk = CameraKinematics(robot, cameras).to(torch.float64)
    m = fk.matrices(torch.tensor(q, dtype=torch.float64))  # (N, 4, 4)
    rows = [
        {"index": i, "name": name, "position": m[i, :3, 3].tolist(), "rotation": m[i, :3, :3].tolist()}
        for i, name in enumerate(cameras)
    ]
    if args.json:
        # not a key: CLI output
        print(json.dumps({"robot": robot.name, "joints": q, "frame": "base", "cameras": rows}, indent=1))
    else:
        for r in rows:
            x, y, z = r["position"]
            print(f"{r['index']:2d} {r['name']:<12} ({x:+.4f}, {y:+.4f}, {z:+.4f})")
    return 0
