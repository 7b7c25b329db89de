"""The `panoptes fk` and `panoptes list` contracts, through the real entry point."""

import json
import subprocess
import sys

import numpy as np

from test_robot import independent_fk


def run_cli(*args):
    out = subprocess.run([sys.executable, "-m", "panoptes.cli.main", *args], capture_output=True, text=True)
    return out


def test_fk_json_contract():
    from panoptes.robot import get_robot

    robot = get_robot("robopanoptes")
    q = [0.3, -0.2, 0.5, 0.0, -0.7, 0.1, 0.2, -0.4, 0.6]
    out = run_cli("fk", "--joints", ",".join(map(str, q)), "--json")
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    cams = doc["cameras"]
    assert [c["name"] for c in cams] == [c.name for c in robot.body_cameras]
    assert [c["index"] for c in cams] == list(range(21))
    for cam, c in zip(robot.body_cameras, cams):
        ref = independent_fk(np.array(q), cam.link, cam.position, cam.rotation_matrix)
        assert np.abs(np.array(c["position"]) - ref[:3, 3]).max() < 1e-6
        assert np.abs(np.array(c["rotation"]) - ref[:3, :3]).max() < 1e-6  # rows


def test_fk_rejects_bad_input():
    out = run_cli("fk", "--joints", "0,0,0", "--json")
    assert out.returncode != 0 and "needs 9 values" in out.stderr
    out = run_cli("fk", "--joints", "2,0,0,0,0,0,0,0,0")
    assert out.returncode != 0 and "outside its range" in out.stderr


def test_list_json_has_every_registry():
    out = run_cli("list", "--json")
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    assert "efficientnet-lite0" in doc["encoders"] and "view-linear" in doc["pose_encodings"]
    assert "sweep" in doc["tasks"] and "ddim" in doc["noise_schedulers"]
