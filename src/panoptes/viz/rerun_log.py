"""One demonstration as a rerun recording (``.rrd``): the cameras in 3-D, moving with the body.

For every step: each camera's image under a pinhole (its field of view) placed at its pose from
forward kinematics of the recorded joints, so the frusta move with the body; the joint angles and
the actions as time series; each camera's mask (1 = the recording marked the frame invalid). The
robot's body is drawn as a line strip through the joint anchors from FK of the same angles.

rerun-sdk is the optional extra ``viz`` (``pip install 'panoptes[viz]'``).
"""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np

from panoptes.errors import DataError
from panoptes.robot.description import RobotDescription
from panoptes.viz.episode import demo_frames

JPEG_QUALITY = 90  # the images as the viewer gets them; the shards hold JPEG already


def import_rerun():
    try:
        import rerun
    except ImportError as e:
        raise ImportError(
            "`panoptes data view --rerun` needs rerun-sdk, the optional extra `viz`: "
            "pip install 'panoptes[viz]' (or pip install rerun-sdk), then open the file with `rerun FILE.rrd`"
        ) from e
    return rerun


def body_points(robot: RobotDescription, joints: np.ndarray) -> np.ndarray:
    """(J + 1, 3): the joint anchors and the head tip at these angles (product of exponentials)."""
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    points = []
    for q, j in zip(joints, robot.joints):
        anchor = np.asarray(j.anchor)
        points.append(T[:3, :3] @ anchor + T[:3, 3])
        R = Rotation.from_rotvec(np.asarray(j.axis) * float(q)).as_matrix()
        step = np.eye(4)
        step[:3, :3] = R
        step[:3, 3] = anchor - R @ anchor  # rotate about the joint's home axis through its home anchor
        T = T @ step
    tip = np.asarray(robot.joints[-1].anchor) + np.array([0.0, 0.0, robot.tip_offset])
    points.append(T[:3, :3] @ tip + T[:3, 3])
    return np.asarray(points)


def log_demo(
    root: str | Path, episode: int, out: str | Path, robot: RobotDescription, *, jpeg_quality: int = JPEG_QUALITY
) -> Path:
    """Write episode ``episode`` of the dataset at ``root`` to the recording ``out``. The dataset is read
    before the file is created, and a recording cut short by an error is removed: no ``.rrd`` is left
    behind that holds less than the episode. Images are logged as JPEG (``rr.EncodedImage``), as the
    shards store them, not as raw pixels."""
    rr = import_rerun()

    frames = demo_frames(root, episode, robot)
    first = next(frames, None)  # a folder that is not a dataset, or a missing episode, raises here
    if first is None:
        raise DataError(f"episode {episode} of {root} has no steps")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream(application_id="panoptes", recording_id=f"{Path(root).name}-episode{episode}")
    try:
        rec.save(str(out))
        _log_steps(rr, rec, robot, itertools.chain([first], frames), jpeg_quality)
        rec.flush()
    except BaseException:
        rec.disconnect()
        out.unlink(missing_ok=True)
        raise
    rec.disconnect()
    return out


def _log_steps(rr, rec, robot: RobotDescription, frames, jpeg_quality: int) -> None:
    import torch

    from panoptes.robot.kinematics import CameraKinematics

    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    kin = None
    for i, (frame, _src) in enumerate(frames):
        if kin is None:
            kin = CameraKinematics(robot, list(frame.cameras)).double()
            for name in frame.cameras:
                cam = robot.camera(name)
                h, w = frame.images[list(frame.cameras).index(name)].shape[:2]
                f = 0.5 * h / np.tan(np.radians(cam.fovy_deg) / 2)
                # MuJoCo's camera frame: x right, y up, looking along -z (RUB)
                rec.log(f"world/cameras/{name}/image", rr.Pinhole(focal_length=f, width=w, height=h,
                        camera_xyz=rr.ViewCoordinates.RUB, image_plane_distance=0.03), static=True)  # fmt: skip
        rec.set_time("step", sequence=i)
        rec.set_time("time", duration=float(frame.time))
        poses = kin.matrices(torch.as_tensor(frame.joints, dtype=torch.float64)).numpy()  # (N_cam, 4, 4)
        for k, name in enumerate(frame.cameras):
            rec.log(f"world/cameras/{name}", rr.Transform3D(translation=poses[k, :3, 3], mat3x3=poses[k, :3, :3]))
            rec.log(f"world/cameras/{name}/image", encoded_image(rr, frame.images[k], jpeg_quality))
            rec.log(f"masks/{name}", rr.Scalars(float(frame.masked[k])))
        rec.log("world/body", rr.LineStrips3D([body_points(robot, frame.joints)], radii=0.004))
        for j, jname in enumerate(robot.joint_names):
            rec.log(f"joints/{jname}/measured", rr.Scalars(float(frame.joints[j])))
            if frame.target is not None:
                rec.log(f"joints/{jname}/action", rr.Scalars(float(frame.target[j])))


def encoded_image(rr, rgb: np.ndarray, quality: int):
    """(H, W, 3) uint8 RGB -> ``rr.EncodedImage`` holding a JPEG of it."""
    import cv2

    ok, jpeg = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError(f"OpenCV could not JPEG-encode an image of shape {rgb.shape}")
    return rr.EncodedImage(contents=jpeg.tobytes(), media_type="image/jpeg")
