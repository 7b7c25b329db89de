"""Camera capture processes -> shared memory -> Frame records, with fake cameras that inject
stalls, dead processes, black frames and failed reads."""

from __future__ import annotations

import time

import numpy as np
import pytest

from panoptes_hw.cameras import (
    CameraConfig,
    CameraDeviceMissing,
    CameraRig,
    CameraRigConfig,
    CameraStartError,
    FakeCameraConfig,
    FrameProblem,
)


def _poll(rig: CameraRig, seconds: float) -> dict[str, list]:
    seen: dict[str, list] = {n: [] for n in rig.camera_names}
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        for f, stat in zip(rig.latest_frames(), rig._last_problem):
            seen[f.camera].append((f.valid, stat, f.seq))
        time.sleep(1 / 30)
    return seen


def test_frames_are_timestamped_rgb_and_transformed_once(robot):
    plain = CameraConfig(name="head_tip", source="fake", width=64, height=48)
    flipped = CameraConfig(
        name="link8_side1", source="fake", width=64, height=48, rotate_180=True, crop=(48, 60), resize=(24, 30)
    )
    with CameraRig(CameraRigConfig(devices=(plain, flipped))) as rig:
        assert rig.camera_names == ["head_tip", "link8_side1"]
        time.sleep(0.15)
        a, b = rig.latest_frames()
        now = time.monotonic()
    assert a.valid and b.valid and 0 <= now - a.timestamp < 0.2 and a.seq > 0
    assert a.image.shape == (48, 64, 3) and b.image.shape == (24, 30, 3)
    assert a.image[0, 0, 1] == 255 and a.image[-1, -1, 1] == 0  # marker top-left as captured
    assert b.image[-1, -1, 1] > 200 and b.image[0, 0, 1] == 0  # turned 180 deg, cropped, resized
    assert a.image[5, 5, 0] == 128 and b.image[0, 0, 0] == 128 + 37  # red carries the camera index: RGB order
    assert (a.image[..., 2] == a.seq & 0xFF).all()  # blue carries the frame number: not torn


def test_stalls_dead_processes_black_frames_and_failed_reads(robot):
    cams = (
        CameraConfig(name="head_tip", source="fake", width=32, height=24),
        CameraConfig(name="head_front", source="fake", width=32, height=24, fake=FakeCameraConfig(die_at_frame=8)),
        CameraConfig(
            name="head_back", source="fake", width=32, height=24, fake=FakeCameraConfig(stall_at_frame=8, stall_s=5.0)
        ),
        CameraConfig(
            name="head_left",
            source="fake",
            width=32,
            height=24,
            min_mean_intensity=20.0,
            fake=FakeCameraConfig(black_at_frame=5, black_count=12, fail_at_frame=30, fail_count=12),
        ),
    )
    cfg = CameraRigConfig(devices=cams, max_age_s=0.3, stall_restart_s=0.8, restart_backoff_s=0.2)
    with CameraRig(cfg) as rig:
        seen = _poll(rig, 2.6)
        stats = {s.camera: s for s in rig.stats()}

    def problems(name):
        return {p for _, p, _ in seen[name]}

    assert stats["head_tip"].restarts == 0 and stats["head_tip"].dropout_rate < 0.1
    # died at frame 8: marked dead, restarted on its own, valid again, sequence numbers carry on
    assert FrameProblem.PROCESS_DEAD in problems("head_front") and stats["head_front"].restarts == 1
    assert seen["head_front"][-1][0] and seen["head_front"][-1][2] > 8
    # stalled at frame 8: frames go stale, the silent process is killed and restarted
    assert FrameProblem.STALE in problems("head_back") and stats["head_back"].restarts == 1
    assert seen["head_back"][-1][0]
    # black frames are counted, and invalid below min_mean_intensity; failed reads are invalid
    assert FrameProblem.DARK in problems("head_left") and FrameProblem.READ_FAILED in problems("head_left")
    assert stats["head_left"].black_frames == 12 and stats["head_left"].read_failures == 12
    assert seen["head_left"][-1][0] and stats["head_left"].restarts == 0
    for name in ("head_front", "head_back", "head_left"):
        assert 0 < stats[name].dropout_rate < 1
        assert stats[name].capture_fps == pytest.approx(30, rel=0.3)


def test_absent_device_is_a_clear_error(tmp_path):
    cam = CameraConfig(name="head_tip", device="/dev/v4l/by-path/pci-0000:00:14.0-usb-0:9:1.0-video-index0")
    with pytest.raises(CameraDeviceMissing, match=r"head_tip -> /dev/v4l/by-path/pci-0000.*ls -l /dev/v4l/by-path"):
        CameraRig(CameraRigConfig(devices=(cam,))).connect()


def test_a_device_that_cannot_be_opened_fails_fast(tmp_path):
    not_a_camera = tmp_path / "video-index0"
    not_a_camera.write_bytes(b"")
    cam = CameraConfig(name="head_tip", device=str(not_a_camera))
    t0 = time.monotonic()
    # the capture process's reason reaches the user
    with pytest.raises(
        CameraStartError, match=r"head_tip .*open_failed.*OSError: camera head_tip: OpenCV could not open"
    ):
        CameraRig(CameraRigConfig(devices=(cam,), ready_timeout_s=10)).connect()
    assert time.monotonic() - t0 < 5


def test_rig_reports_no_frame_before_the_first_one():
    cam = CameraConfig(
        name="head_tip", source="fake", width=16, height=12, fake=FakeCameraConfig(stall_at_frame=0, stall_s=0.6)
    )
    rig = CameraRig(CameraRigConfig(devices=(cam,), stall_restart_s=5.0))
    rig.connect(wait=False)
    try:
        (f,) = rig.latest_frames()
        assert f.valid is False and f.timestamp == -1.0 and f.image.shape == (12, 16, 3) and not f.image.any()
    finally:
        rig.disconnect()
    stats = rig.stats()[0]
    assert stats.deliveries == 1 and stats.invalid_deliveries == 1 and stats.last_problem is FrameProblem.NO_FRAME
    assert np.isnan(stats.age_p50_s)


def test_every_camera_source_kind_has_a_registered_source():
    from panoptes_hw.cameras.config import CameraSourceKind
    from panoptes_hw.cameras.sources import camera_sources
    from panoptes_hw.twin.cameras import open_twin_camera

    assert camera_sources.names() == sorted(k.value for k in CameraSourceKind)
    assert camera_sources.get("twin") is open_twin_camera  # the twin adds its own
