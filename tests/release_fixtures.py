"""Files in the RoboPanoptes release's formats, written from ../shared/docs/formats.md alone.

``write_release_zarr`` writes a zarr v2 zip the way §1.2-1.6 describe it (stored entries, Blosc zstd
joints, Blosc lz4 poses, per-frame JPEG XL images in BGR, ``meta/episode_ends``); the camera poses come
from MuJoCo (``mj_kinematics`` on the simulator's model), as the authors' did, flattened interleaved.
"""

from __future__ import annotations

import json
import math
import zipfile
from pathlib import Path

import imagecodecs
import numpy as np

from panoptes.data.synthetic import gradient_images, joint_trajectory
from panoptes.interop.robopanoptes_zarr import RELEASE_CAMERAS
from panoptes.sim.backend import import_mujoco
from panoptes.sim.scene import SceneBuilder

BLOSC_ZSTD = {"id": "blosc", "cname": "zstd", "clevel": 5, "shuffle": 1, "blocksize": 0}
BLOSC_LZ4 = {"id": "blosc", "cname": "lz4", "clevel": 5, "shuffle": 0, "blocksize": 0}
JPEGXL = {
    "id": "imagecodecs_jpegxl",
    "level": 99,
    "numthreads": 1,
    "lossless": False,
    "effort": None,
    "distance": None,
    "decodingspeed": None,
    "photometric": None,
    "planar": None,
    "usecontainer": None,
}


def _zarray(shape, chunks, dtype: str, compressor) -> bytes:
    meta = {
        "chunks": list(chunks),
        "compressor": compressor,
        "dtype": dtype,
        "fill_value": 0,
        "filters": None,
        "order": "C",
        "shape": list(shape),
        "zarr_format": 2,
    }
    return json.dumps(meta, indent=4, sort_keys=True).encode()


def _encode(chunk: np.ndarray, compressor) -> bytes:
    if compressor is None:
        return chunk.tobytes()
    if compressor["id"] == "blosc":
        shuffle = compressor["shuffle"]
        return imagecodecs.blosc_encode(
            chunk.tobytes(), level=5, compressor=compressor["cname"], shuffle=shuffle, typesize=chunk.dtype.itemsize
        )
    return imagecodecs.jpegxl_encode(chunk[0], level=99, numthreads=1)


def write_array(zf: zipfile.ZipFile, name: str, data: np.ndarray, chunk0: int, compressor, dtype: str) -> None:
    chunks = (chunk0, *data.shape[1:])
    zf.writestr(f"{name}/.zarray", _zarray(data.shape, chunks, dtype, compressor))
    for ci in range(-(-data.shape[0] // chunk0)):
        part = data[ci * chunk0 : (ci + 1) * chunk0]
        if len(part) < chunk0:  # edge chunks are stored whole, padded with the fill value
            part = np.concatenate([part, np.zeros((chunk0 - len(part), *data.shape[1:]), data.dtype)])
        key = ".".join([str(ci)] + ["0"] * (data.ndim - 1))
        zf.writestr(f"{name}/{key}", _encode(np.ascontiguousarray(part), compressor))


def mujoco_camera_poses(robot, joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(L, J) model joints -> (L, 21, 3) positions and (L, 21, 6) interleaved orientations, from MuJoCo."""
    mj = import_mujoco()
    model = SceneBuilder(robot=robot).compile()
    data = mj.MjData(model)
    ids = [mj.mj_name2id(model, mj.mjtObj.mjOBJ_CAMERA, n) for n in RELEASE_CAMERAS]
    pos = np.zeros((len(joints), len(ids), 3))
    ori = np.zeros((len(joints), len(ids), 6))
    for t, q in enumerate(joints):
        data.qpos[: robot.n_joints] = q
        mj.mj_kinematics(model, data)
        mj.mj_camlight(model, data)  # camera frames are computed here, not in mj_kinematics
        for c, cid in enumerate(ids):
            pos[t, c] = data.cam_xpos[cid]
            R = data.cam_xmat[cid].reshape(3, 3)
            ori[t, c] = R[:, :2].reshape(-1)  # row by row over the first two columns: [R00, R01, R10, ...]
    return pos, ori


def make_release_episodes(robot, lengths, *, image_size: int = 32, seed: int = 0, hz: float = 30.0):
    """Per episode: servo joints, leader actions (servo rad), RGB images (L, 21, H, W, 3), poses."""
    rng = np.random.default_rng(seed)
    cams = [robot.camera_names.index(n) for n in RELEASE_CAMERAS]
    out = []
    for n in lengths:
        q = joint_trajectory(robot, n + 1, rng, hz)
        images = np.stack([gradient_images(q[i], robot, cams, (image_size, image_size)) for i in range(n)])
        pos, ori = mujoco_camera_poses(robot, q[:n])
        out.append({"joints": q[:n], "action": q[1:], "images": images, "pos": pos, "ori": ori})
    return out


def write_release_zarr(path: Path, episodes) -> Path:
    """Write the episodes (model radians, RGB images) as the release would store them."""
    cat = {k: np.concatenate([e[k] for e in episodes]) for k in ("joints", "action", "images", "pos", "ori")}
    L0 = len(episodes[0]["joints"])
    ends = np.cumsum([len(e["joints"]) for e in episodes]).astype("<i8")
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED) as zf:
        for g in (".zgroup", "data/.zgroup", "meta/.zgroup"):
            zf.writestr(g, json.dumps({"zarr_format": 2}))
        zf.writestr("meta/episode_ends/.zarray", _zarray(ends.shape, ends.shape, "<i8", None))
        zf.writestr("meta/episode_ends/.zattrs", "{}")
        zf.writestr("meta/episode_ends/0", ends.tobytes())
        write_array(zf, "data/joint_pos", cat["joints"] + math.pi, L0, BLOSC_ZSTD, "<f8")
        write_array(zf, "data/joint_vel", np.zeros_like(cat["joints"]), L0, BLOSC_ZSTD, "<f8")
        write_array(zf, "data/action", cat["action"] + math.pi, L0, BLOSC_ZSTD, "<f8")
        write_array(zf, "data/camera_pos", cat["pos"], L0, BLOSC_LZ4, "<f8")
        write_array(zf, "data/camera_ori", cat["ori"], L0, BLOSC_LZ4, "<f8")
        bgr = cat["images"][..., ::-1]
        for i in range(len(RELEASE_CAMERAS)):
            write_array(zf, f"data/camera{i}_rgb", np.ascontiguousarray(bgr[:, i]), 1, JPEGXL, "|u1")
    return path
