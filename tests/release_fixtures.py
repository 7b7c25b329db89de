"""Files in the RoboPanoptes release's formats, written from docs/formats.md alone.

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
        # one chunk, re-chunked to int(1.5 E) as the buffer grew: the chunk is longer than the array
        chunk = max(len(ends), int(1.5 * len(ends)))
        zf.writestr("meta/episode_ends/.zarray", _zarray(ends.shape, (chunk,), "<i8", None))
        zf.writestr("meta/episode_ends/.zattrs", "{}")
        zf.writestr("meta/episode_ends/0", np.concatenate([ends, np.zeros(chunk - len(ends), "<i8")]).tobytes())
        write_array(zf, "data/joint_pos", cat["joints"] + math.pi, L0, BLOSC_ZSTD, "<f8")
        write_array(zf, "data/joint_vel", np.zeros_like(cat["joints"]), L0, BLOSC_ZSTD, "<f8")
        write_array(zf, "data/action", cat["action"] + math.pi, L0, BLOSC_ZSTD, "<f8")
        write_array(zf, "data/camera_pos", cat["pos"], L0, BLOSC_LZ4, "<f8")
        write_array(zf, "data/camera_ori", cat["ori"], L0, BLOSC_LZ4, "<f8")
        bgr = cat["images"][..., ::-1]
        for i in range(len(RELEASE_CAMERAS)):
            write_array(zf, f"data/camera{i}_rgb", np.ascontiguousarray(bgr[:, i]), 1, JPEGXL, "|u1")
    return path


# ---- the release's checkpoint (docs/formats.md §2) ------------------------------------------------------------


# ---- test-size image models, as the release's cfg would name them -----------------------------------------
# timm's own ViT-B/16 CLIP definition (its pre-norm, activation and LayerNorm eps) with only the sizes
# changed, registered in timm under names a release cfg can carry in ``obs_encoder.model_name``, the way
# the authors' carries ``vit_base_patch16_clip_224.openai``. Nothing of panoptes decides how they are built.
TINY_MODEL = "panoptes_test_clip_w48_d2_h2_p16_32.openai"
OTHER_MODEL = "panoptes_test_clip_w32_d1_h4_p8_32"


def _clip_tower(**sizes):
    from timm.models.vision_transformer import vit_base_patch16_clip_224

    def build(pretrained: bool = False, **kwargs):
        return vit_base_patch16_clip_224(pretrained=False, **{**kwargs, **sizes})

    return build


def _register_test_models() -> None:
    import timm
    from timm.models import register_model

    for name, sizes in {
        TINY_MODEL: {"embed_dim": 48, "depth": 2, "num_heads": 2, "patch_size": 16, "img_size": 32},
        OTHER_MODEL: {"embed_dim": 32, "depth": 1, "num_heads": 4, "patch_size": 8, "img_size": 32},
    }.items():
        arch = name.split(".")[0]
        if not timm.is_model(arch):
            fn = _clip_tower(**sizes)
            fn.__name__ = fn.__qualname__ = arch
            register_model(fn)


_register_test_models()


def release_state_dict(
    *,
    n_emb: int = 768,
    vit_width: int = 768,
    vit_depth: int = 12,
    vit_patch: int = 16,
    img: int = 224,
    n_layers: int = 7,
    n_cam: int = 21,
    T_o: int = 2,
    T_p: int = 16,
    J: int = 9,
    seed: int = 0,
) -> dict:
    """A policy state dict with the key names and shapes of docs/formats.md §2.4, random values."""
    import torch

    g = torch.Generator().manual_seed(seed)

    def r(*shape, std=0.02, mean=0.0):
        return torch.randn(*shape, generator=g) * std + mean

    sd = {"_dummy_variable": torch.empty(0), "obs_encoder._dummy_variable": torch.empty(0)}
    sd["model._dummy_variable"] = torch.empty(0)
    vit = "obs_encoder.key_model_map.camera0_rgb."
    w, n_tok = vit_width, (img // vit_patch) ** 2 + 1
    sd[vit + "cls_token"] = r(1, 1, w)
    sd[vit + "pos_embed"] = r(1, n_tok, w)
    sd[vit + "patch_embed.proj.weight"] = r(w, 3, vit_patch, vit_patch)
    for norm in ("norm_pre", "norm"):
        sd[vit + f"{norm}.weight"], sd[vit + f"{norm}.bias"] = r(w, std=0.1, mean=1.0), r(w)
    for b in range(vit_depth):
        p = f"{vit}blocks.{b}."
        for norm in ("norm1", "norm2"):
            sd[p + f"{norm}.weight"], sd[p + f"{norm}.bias"] = r(w, std=0.1, mean=1.0), r(w)
        for name, (o, i) in {
            "attn.qkv": (3 * w, w),
            "attn.proj": (w, w),
            "mlp.fc1": (4 * w, w),
            "mlp.fc2": (w, 4 * w),
        }.items():
            sd[p + f"{name}.weight"], sd[p + f"{name}.bias"] = r(o, i), r(o)
    proj = "obs_encoder.key_projection_map."
    for key, (o, i) in {
        "camera0_rgb": (n_emb // 2, w),
        "joint_pos": (n_emb, J),
        "camera_pos": (n_emb // 4, 3),
        "camera_ori": (n_emb // 4, 6),
    }.items():
        sd[proj + f"{key}.weight"], sd[proj + f"{key}.bias"] = r(o, i, std=0.2), r(o)
    sd["model.pos_emb"] = r(1, T_p, n_emb)
    sd["model.cond_pos_emb"] = r(1, T_o * n_cam + T_o + 1, n_emb)
    sd["model.input_emb.weight"], sd["model.input_emb.bias"] = r(n_emb, J, std=0.2), r(n_emb)
    sd["model.head.weight"], sd["model.head.bias"] = r(J, n_emb, std=0.2), r(J)
    sd["model.ln_f.weight"], sd["model.ln_f.bias"] = r(n_emb, std=0.1, mean=1.0), r(n_emb)
    for layer in range(n_layers):
        p = f"model.decoder.layers.{layer}."
        for attn in ("self_attn", "multihead_attn"):
            sd[p + f"{attn}.in_proj_weight"], sd[p + f"{attn}.in_proj_bias"] = r(3 * n_emb, n_emb), r(3 * n_emb)
            sd[p + f"{attn}.out_proj.weight"], sd[p + f"{attn}.out_proj.bias"] = r(n_emb, n_emb), r(n_emb)
        sd[p + "linear1.weight"], sd[p + "linear1.bias"] = r(4 * n_emb, n_emb), r(4 * n_emb)
        sd[p + "linear2.weight"], sd[p + "linear2.bias"] = r(n_emb, 4 * n_emb), r(n_emb)
        for norm in ("norm1", "norm2", "norm3"):
            sd[p + f"{norm}.weight"], sd[p + f"{norm}.bias"] = r(n_emb, std=0.1, mean=1.0), r(n_emb)
    dims = {"action": J, "joint_pos": J, "camera_pos": 3 * n_cam, "camera_ori": 6 * n_cam}
    dims |= {f"camera{i}_rgb": 1 for i in range(n_cam)}
    for key, d in dims.items():
        p = f"normalizer.params_dict.{key}."
        if key.endswith("_rgb"):  # images are the identity (§1.8)
            lo, hi = torch.zeros(d), torch.ones(d)
            scale, offset = torch.ones(d), torch.zeros(d)
        else:
            lo = r(d, std=0.3) + (math.pi - 0.8 if key in ("action", "joint_pos") else -0.4)
            hi = lo + 0.5 + torch.rand(d, generator=g)
            scale = 2 / (hi - lo)
            offset = -1 - scale * lo
        sd[p + "offset"], sd[p + "scale"] = offset, scale
        mean = (lo + hi) / 2
        std = (hi - lo) / 4
        for stat, v in {"max": hi, "mean": mean, "min": lo, "std": std}.items():
            sd[p + f"input_stats.{stat}"] = v
    return sd


def release_cfg(task: str = "sweep", model_name: str = "vit_base_patch16_clip_224.openai") -> dict:
    """A resolved workspace cfg with the top-level keys of docs/formats.md §2.2, in their order."""
    cams = {f"camera{i}_rgb": {"shape": [3, 224, 224], "type": "rgb", "horizon": 2} for i in range(21)}
    low = {"joint_pos": [9], "camera_pos": [21, 3], "camera_ori": [21, 6]}
    shape_meta = {"obs": cams | {k: {"shape": v, "horizon": 2} for k, v in low.items()}, "action": {"shape": [9]}}
    return {
        "name": "train_diffusion_transformer_timm",
        "_target_": "diffusion_policy.workspace.train_diffusion_transformer_timm_workspace."
        "TrainDiffusionTransformerTimmWorkspace",
        "task_name": task,
        "shape_meta": shape_meta,
        "exp_name": "default",
        "n_action_steps": 8,
        "n_emb": 768,
        "policy": {
            "_target_": "diffusion_policy.policy.diffusion_transformer_timm_policy.DiffusionTransformerTimmPolicy",
            "noise_scheduler": {
                "_target_": "diffusers.DDIMScheduler",
                "num_train_timesteps": 50,
                "beta_schedule": "squaredcos_cap_v2",
                "clip_sample": True,
                "set_alpha_to_one": True,
                "steps_offset": 0,
                "prediction_type": "epsilon",
            },
            "obs_encoder": {
                "_target_": "diffusion_policy.model.vision.transformer_obs_encoder.TransformerObsEncoder",
                "model_name": model_name,
                "pretrained": True,
                "frozen": False,
                "transforms": [{"_target_": "torchvision.transforms.ColorJitter", "brightness": [0.7, 1.3]}],
            },
            "num_inference_steps": 16,
            "input_pertub": 0.1,
        },
        "ema": {"_target_": "diffusion_policy.model.diffusion.ema_model.EMAModel", "power": 0.75},
        "dataloader": {"batch_size": 32},
        "val_dataloader": {"batch_size": 32},
        "optimizer": {"lr": 3e-4},
        "training": {"use_ema": True, "resume": False},
        "logging": {"mode": "online"},
        "checkpoint": {"topk": {"k": 5}},
        "output_dir": "data/outputs/x",
        "multi_run": {"run_dir": "data/outputs/x"},
        "task": {"name": task, "dataset": {"_target_": "x.SnakeBlockPushDataset"}},
    }


def write_release_checkpoint(
    path: Path, state: dict, ema_state: dict | None = None, cfg: dict | None = None, *, model_name: str | None = None
) -> Path:
    """torch.save of the workspace payload with dill, as base_workspace.save_checkpoint writes it (§2.1-2.2);
    ``model_name``: the cfg's image model (default: the release's)."""
    import dill
    import torch
    from omegaconf import OmegaConf

    conf = OmegaConf.create(cfg or (release_cfg(model_name=model_name) if model_name else release_cfg()))
    OmegaConf.set_struct(conf, True)
    payload = {
        "cfg": conf,
        "state_dicts": {"model": state, "ema_model": ema_state if ema_state is not None else state},
        "pickles": {"_output_dir": dill.dumps(None), "global_step": dill.dumps(1234), "epoch": dill.dumps(7)},
    }
    with open(path, "wb") as f:
        torch.save(payload, f, pickle_module=dill)
    return path
