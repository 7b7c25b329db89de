"""``panoptes data view --rerun``: the recording verifies in rerun's own tool and holds every camera,
mask and joint series; without the optional extra the error says how to get it."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from panoptes.data.synthetic import write_synthetic_dataset
from panoptes.robot.registry import get_robot


def _parser():
    from panoptes.cli.main import build_parser

    parser = build_parser()  # `panoptes data view` as the command line has it
    return parser


def test_rerun_recording_verifies_and_holds_cameras_masks_and_joints(tmp_path):
    pytest.importorskip("rerun", reason="rerun-sdk is the optional extra `viz` (pip install 'panoptes[viz]')")
    robot = get_robot("robopanoptes")
    root = tmp_path / "demos"
    write_synthetic_dataset(root, robot, 1, 4, 32, seed=2, dropout=0.2)
    out = tmp_path / "ep.rrd"
    args = _parser().parse_args(["data", "view", str(root), "--episode", "0", "--rerun", str(out)])
    assert args.func(args) == 0 and out.stat().st_size > 10_000
    exe = shutil.which("rerun", path=str(Path(sys.executable).parent)) or shutil.which("rerun")
    verify = subprocess.run([exe, "rrd", "verify", str(out)], capture_output=True, text=True, timeout=120)
    assert verify.returncode == 0, verify.stderr
    printed = subprocess.run([exe, "rrd", "print", str(out)], capture_output=True, text=True, timeout=120).stdout
    for cam in robot.camera_names:
        assert f"world/cameras/{cam}" in printed and f"masks/{cam}" in printed
    for joint in robot.joint_names:
        assert f"joints/{joint}/measured" in printed and f"joints/{joint}/action" in printed
    assert "Pinhole" in printed and "world/body" in printed
    assert "EncodedImage" in printed  # the images go in as JPEG, not as raw pixels


def test_a_folder_that_is_not_a_dataset_leaves_no_recording(tmp_path):
    pytest.importorskip("rerun", reason="rerun-sdk is the optional extra `viz` (pip install 'panoptes[viz]')")
    from panoptes.errors import UserError

    (tmp_path / "not-a-dataset").mkdir()
    out = tmp_path / "ep0.rrd"
    args = _parser().parse_args(
        ["data", "view", str(tmp_path / "not-a-dataset"), "--episode", "0", "--rerun", str(out)]
    )
    with pytest.raises(UserError, match="not a panoptes dataset"):
        args.func(args)
    assert not out.exists()


def test_without_rerun_the_error_says_which_extra(tmp_path, monkeypatch):
    robot = get_robot("robopanoptes")
    root = tmp_path / "demos"
    write_synthetic_dataset(root, robot, 1, 2, 16, seed=0)
    monkeypatch.setitem(sys.modules, "rerun", None)  # as if rerun-sdk were not installed
    args = _parser().parse_args(["data", "view", str(root), "--rerun", str(tmp_path / "x.rrd")])
    with pytest.raises(ImportError, match=r"panoptes\[viz\]"):
        args.func(args)
