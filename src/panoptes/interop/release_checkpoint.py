"""Import the RoboPanoptes release's workspace checkpoint (``sweep.ckpt``) as a panoptes checkpoint.

The file is a ``torch.save`` zip written with ``pickle_module=dill`` (docs/formats.md §2.1-2.3) holding
``cfg`` (an OmegaConf DictConfig), ``state_dicts`` (``model``, ``ema_model``) and ``pickles``.

**No arbitrary code runs while reading it.** ``RestrictedUnpickler`` resolves only the globals listed
in ``ALLOWED_GLOBALS``, each to something harmless: the OmegaConf classes to inert stand-ins that only
record their state (OmegaConf need not be installed), dill's ``_load_type`` to a lookup among a few
builtin types (dill need not be installed), ``typing.Any`` to a marker, and the tensor-rebuilding
functions torch itself uses. Any other global is refused with its name. Tensor storages come through
torch's own persistent-id mechanism.

The state dict is mapped key by key onto ``ReleasePolicy`` (``policy.arch: robopanoptes-release``);
the import fails unless every tensor lands somewhere and every parameter is filled. The result is
written with the same ``checkpoint_metadata`` the trainer uses, so ``load_policy`` (and with it
``panoptes sim eval`` and ``panoptes rollout``) reads it like any other checkpoint.
"""

from __future__ import annotations

import codecs
import collections
import io
import os
import pickle
import types
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from panoptes.config import ExperimentConfig
from panoptes.errors import MissingFileError, UserError
from panoptes.robot.description import RobotDescription


class ReleaseCheckpointError(UserError, ValueError):
    pass


# ---- the restricted unpickler ---------------------------------------------------------------------------


class _Recorded:
    """An inert stand-in for an OmegaConf object: unpickling only stores its state."""

    def __setstate__(self, state: Any) -> None:
        self.state = state


def _stand_in(qualname: str) -> type:
    return type(qualname.rsplit(".", 1)[1], (_Recorded,), {"qualname": qualname})


_ANY = type("AnyMarker", (), {"__repr__": lambda self: "typing.Any"})()
_DILL_TYPES = {t.__name__: t for t in (dict, list, tuple, set, frozenset, str, bytes, int, float, bool, object)}
_DILL_TYPES |= {"NoneType": type(None), "DictType": dict, "ListType": list, "TupleType": tuple}


def _load_type(name: str) -> type:
    if name not in _DILL_TYPES:
        raise pickle.UnpicklingError(f"dill type {name!r} is not one the release's checkpoint uses; refused")
    return _DILL_TYPES[name]


_OMEGACONF = (
    "omegaconf.dictconfig.DictConfig",
    "omegaconf.listconfig.ListConfig",
    "omegaconf.base.ContainerMetadata",
    "omegaconf.base.Metadata",
    "omegaconf.nodes.AnyNode",
    "omegaconf.nodes.StringNode",
    "omegaconf.nodes.IntegerNode",
    "omegaconf.nodes.FloatNode",
    "omegaconf.nodes.BooleanNode",
)
ALLOWED_GLOBALS: dict[str, Any] = {
    "_codecs.encode": codecs.encode,  # how protocol 2 pickles bytes
    "collections.OrderedDict": collections.OrderedDict,
    "collections.defaultdict": collections.defaultdict,
    "dill._dill._load_type": _load_type,
    "typing.Any": _ANY,
    "torch._utils._rebuild_tensor_v2": torch._utils._rebuild_tensor_v2,
    "torch._utils._rebuild_parameter": torch._utils._rebuild_parameter,
    **{name: _stand_in(name) for name in _OMEGACONF},
}


class RestrictedUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        qualname = f"{module}.{name}"
        if qualname not in ALLOWED_GLOBALS:
            raise pickle.UnpicklingError(
                f"the checkpoint references {qualname!r}, which this importer does not allow (it reads only "
                f"tensors, dicts and OmegaConf configs: {', '.join(sorted(ALLOWED_GLOBALS))}). It is not the "
                "release's checkpoint, or it holds code: refusing to load it"
            )
        return ALLOWED_GLOBALS[qualname]


def _restricted_pickle_module() -> types.ModuleType:
    """What ``torch.load(pickle_module=...)`` needs: ``Unpickler`` and ``load``."""
    module = types.ModuleType("panoptes_restricted_pickle")
    module.Unpickler = RestrictedUnpickler
    module.load = lambda f, **kw: RestrictedUnpickler(f, **kw).load()
    module.__name__ = "panoptes_restricted_pickle"
    return module


def to_plain(obj: Any) -> Any:
    """OmegaConf stand-ins -> plain dicts, lists and values (the resolved config as written)."""
    if isinstance(obj, _Recorded):
        state = getattr(obj, "state", {})
        if "_content" in state:
            return to_plain(state["_content"])
        if "_val" in state:
            return to_plain(state["_val"])
        return None
    if isinstance(obj, dict):
        return {str(k): to_plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [to_plain(v) for v in obj]
    return obj


@dataclass(kw_only=True)
class ReleaseCheckpoint:
    path: Path
    cfg: dict[str, Any]
    state_dicts: dict[str, dict[str, torch.Tensor]]
    global_step: int | None = None
    epoch: int | None = None


def read_release_checkpoint(path: str | os.PathLike) -> ReleaseCheckpoint:
    path = Path(path)
    if not path.exists():
        raise MissingFileError(f"checkpoint {path} does not exist")
    try:
        payload = torch.load(path, map_location="cpu", pickle_module=_restricted_pickle_module(), weights_only=False)
    except pickle.UnpicklingError as e:
        raise ReleaseCheckpointError(f"{path}: {e}") from e
    if not isinstance(payload, dict) or not {"cfg", "state_dicts"} <= set(payload):
        keys = sorted(payload) if isinstance(payload, dict) else type(payload).__name__
        raise ReleaseCheckpointError(f"{path}: expected a workspace payload with 'cfg' and 'state_dicts', got {keys}")
    counters: dict[str, int | None] = {}
    for key in ("global_step", "epoch"):
        blob = payload.get("pickles", {}).get(key)
        counters[key] = RestrictedUnpickler(io.BytesIO(blob)).load() if isinstance(blob, bytes) else None
    return ReleaseCheckpoint(
        path=path,
        cfg=to_plain(payload["cfg"]),
        state_dicts={k: dict(v) for k, v in payload["state_dicts"].items()},
        global_step=counters["global_step"],
        epoch=counters["epoch"],
    )


# ---- key mapping -----------------------------------------------------------------------------------------

PLACEHOLDERS = ("_dummy_variable", "obs_encoder._dummy_variable", "model._dummy_variable")  # empty (0,) tensors
_PREFIXES = (
    ("obs_encoder.key_model_map.camera0_rgb.", "encoder.backbone."),
    ("obs_encoder.key_projection_map.camera0_rgb.", "image_proj."),
    ("obs_encoder.key_projection_map.joint_pos.", "joint_proj."),
    ("obs_encoder.key_projection_map.camera_pos.", "pos_proj."),
    ("obs_encoder.key_projection_map.camera_ori.", "ori_proj."),
    ("model.input_emb.", "transformer.action_proj."),
    ("model.decoder.", "transformer.decoder."),
    ("model.ln_f.", "transformer.final_norm."),
    ("model.head.", "transformer.head."),
    ("normalizer.", "normalizer."),
)
_EXACT = {"model.pos_emb": "transformer.action_position", "model.cond_pos_emb": "step_token.cond_pos_emb"}


def panoptes_key(release_key: str) -> str | None:
    """The ``ReleasePolicy`` key a release key maps to, or None when it has no place."""
    if release_key in _EXACT:
        return _EXACT[release_key]
    for src, dst in _PREFIXES:
        if release_key.startswith(src):
            return dst + release_key[len(src) :]
    return None


@dataclass(kw_only=True)
class KeyAccounting:
    source_keys: int = 0
    source_values: int = 0
    loaded: int = 0
    loaded_values: int = 0
    placeholders: int = 0
    left_over: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    shape_mismatch: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not (self.left_over or self.missing or self.shape_mismatch)

    def summary(self) -> str:
        return (
            f"{self.source_keys} tensors ({self.source_values:,} values) in the release state dict: "
            f"{self.loaded} loaded ({self.loaded_values:,} values), {self.placeholders} empty placeholders checked, "
            f"{len(self.left_over)} left over, {len(self.missing)} missing, {len(self.shape_mismatch)} of the wrong shape"
        )


def map_state_dict(
    state: dict[str, torch.Tensor], policy: torch.nn.Module
) -> tuple[dict[str, torch.Tensor], KeyAccounting]:
    target = policy.state_dict()
    acc = KeyAccounting(source_keys=len(state), source_values=sum(t.numel() for t in state.values()))
    mapped: dict[str, torch.Tensor] = {}
    for key, tensor in state.items():
        if key in PLACEHOLDERS:
            if tensor.numel():
                acc.left_over.append(f"{key} (a placeholder, expected empty, holds {tensor.numel()} values)")
            else:
                acc.placeholders += 1
            continue
        dst = panoptes_key(key)
        if dst is None or dst not in target:
            acc.left_over.append(key)
        elif tuple(target[dst].shape) != tuple(tensor.shape):
            acc.shape_mismatch.append(f"{key} {tuple(tensor.shape)} -> {dst} {tuple(target[dst].shape)}")
        else:
            mapped[dst] = tensor
            acc.loaded += 1
            acc.loaded_values += tensor.numel()
    acc.missing = sorted(set(target) - set(mapped))
    return mapped, acc


# ---- config ---------------------------------------------------------------------------------------------


def _find(cfg: dict[str, Any], names: tuple[str, ...]) -> Any:
    """The first of ``names`` anywhere under cfg['policy'] (depth first), else None."""

    def walk(node: Any) -> Any:
        if isinstance(node, dict):
            for n in names:
                if n in node and not isinstance(node[n], dict | list):
                    return node[n]
            for v in node.values():
                found = walk(v)
                if found is not None:
                    return found
        return None

    return walk(cfg.get("policy", {}))


def _image_model(ckpt: ReleaseCheckpoint, state: dict[str, torch.Tensor], notes: list[str]):
    """The ViT the release's cfg names (``policy.obs_encoder.model_name``), as timm defines it, checked
    against the weights: width, depth, patch and token count must be the named model's."""
    from panoptes.encoders.release_vit import RELEASE_DEFAULT_MODEL, vit_architecture
    from panoptes.errors import ConfigError

    name = _find(ckpt.cfg, ("model_name",))
    if name is None:
        name = f"{RELEASE_DEFAULT_MODEL}.openai"
        notes.append(f"cfg names no image model: using {name} (the release's TransformerObsEncoder default)")
    try:
        arch = vit_architecture(str(name))
    except ConfigError as e:
        raise ReleaseCheckpointError(f"{ckpt.path}: {e}") from None
    vit = "obs_encoder.key_model_map.camera0_rgb."
    proj = state[vit + "patch_embed.proj.weight"]
    weights = {
        "width": int(state[vit + "cls_token"].shape[-1]),
        "depth": len({k.split(".")[4] for k in state if k.startswith(vit + "blocks.")}),
        "patch": int(proj.shape[-1]),
        "tokens": int(state[vit + "pos_embed"].shape[1]),
    }
    named = {k: getattr(arch, k) for k in weights}
    if weights != named:
        differ = ", ".join(f"{k} {weights[k]} (the model's {named[k]})" for k in weights if weights[k] != named[k])
        raise ReleaseCheckpointError(
            f"{ckpt.path}: its cfg names the image model {name!r}, but its ViT weights are not that model's: {differ}"
        )
    notes.append(
        f"image model {name}: timm's {arch.model}, width {arch.width}, depth {arch.depth}, {arch.heads} heads, "
        f"patch {arch.patch}, {arch.image_size} px, LayerNorm eps {arch.norm_eps:g}"
    )
    return arch


def experiment_for(
    ckpt: ReleaseCheckpoint, state: dict[str, torch.Tensor], n_cameras: int
) -> tuple[ExperimentConfig, list[str]]:
    """The panoptes experiment that rebuilds the release's network: the ViT its cfg names (checked
    against the weights), the decoder's sizes from the tensors' shapes,
    the head count and schedule from the release's cfg where it says. Returns notes on each choice."""
    notes: list[str] = []
    try:
        pos_emb, cond = state["model.pos_emb"], state["model.cond_pos_emb"]
        d_ff = state["model.decoder.layers.0.linear1.weight"].shape[0]
        vit = _image_model(ckpt, state, notes)
    except KeyError as e:
        raise ReleaseCheckpointError(f"{ckpt.path}: the state dict lacks {e}; is it the release's policy?") from None
    if sum(k.startswith("obs_encoder.key_model_map.") and k.endswith(".cls_token") for k in state) != 1:
        raise ReleaseCheckpointError(
            f"{ckpt.path}: one image model per camera (share_rgb_model off) is not supported; the release shares one"
        )
    n_layers = len({k.split(".")[3] for k in state if k.startswith("model.decoder.layers.")})
    d_model, T_p = int(pos_emb.shape[2]), int(pos_emb.shape[1])
    T_o, rem = divmod(int(cond.shape[1]) - 1, n_cameras + 1)
    if rem:
        raise ReleaseCheckpointError(
            f"{ckpt.path}: cond_pos_emb has {cond.shape[1]} positions, not T_o * {n_cameras + 1} + 1"
        )
    heads = _find(ckpt.cfg, ("n_head", "n_heads", "num_heads", "nhead"))
    if heads is None:
        heads = 8
        notes.append("cfg names no decoder head count: using 8 (docs/robot.md, the release's setting)")
    scheduler = (ckpt.cfg.get("policy") or {}).get("noise_scheduler") or {}
    steps = (ckpt.cfg.get("policy") or {}).get("num_inference_steps") or 16
    from panoptes.config import experiment_from_dict

    cfg = experiment_from_dict(
        {
            "name": f"robopanoptes-release-{ckpt.cfg.get('task_name') or ckpt.path.stem}",
            "task": str(ckpt.cfg.get("task_name") or "sweep"),
            "encoder": {
                "name": "release-vit",
                "timm_model": vit.model,
                "weights": "random",
                "frozen": True,
                "input_size": vit.image_size,
            },
            "observation": {"variant": "whole-body", "center_crop": True},
            "policy": {
                "arch": "robopanoptes-release",
                "T_o": T_o,
                "T_p": T_p,
                "T_a": min(8, T_p),
                "n_layers": n_layers,
                "d_model": d_model,
                "n_heads": int(heads),
                "d_ff": int(d_ff),
                "dropout": float(_find(ckpt.cfg, ("p_drop_attn", "dropout")) or 0.1),
                "image_dim": d_model // 2,
            },
            "diffusion": {
                "scheduler": "ddim",
                "train_steps": int(scheduler.get("num_train_timesteps", 50)),
                "inference_steps": int(steps),
                "beta_schedule": str(scheduler.get("beta_schedule", "squaredcos_cap_v2")),
                "prediction_type": str(scheduler.get("prediction_type", "epsilon")),
                "clip_sample": bool(scheduler.get("clip_sample", True)),
            },
        }
    )
    return cfg, notes


# ---- the import -----------------------------------------------------------------------------------------


@dataclass(kw_only=True)
class ImportResult:
    out: Path
    accounting: KeyAccounting
    which: str
    notes: list[str]
    global_step: int | None
    epoch: int | None


def build_release_policy(
    ckpt: ReleaseCheckpoint, robot: RobotDescription, which: str = "ema_model"
) -> tuple[torch.nn.Module, ExperimentConfig, KeyAccounting, list[str]]:
    from panoptes.policy.archs import build_policy

    if which not in ckpt.state_dicts:
        raise ReleaseCheckpointError(f"{ckpt.path}: no state dict {which!r}; it holds {sorted(ckpt.state_dicts)}")
    state = ckpt.state_dicts[which]
    cfg, notes = experiment_for(ckpt, state, len(robot.body_cameras))
    policy = build_policy(cfg, robot)
    mapped, acc = map_state_dict(state, policy)
    if not acc.ok:
        raise ReleaseCheckpointError(
            f"{ckpt.path}: {acc.summary()}. Left over: {acc.left_over[:6]}; missing: {acc.missing[:6]}; "
            f"wrong shape: {acc.shape_mismatch[:6]}"
        )
    policy.load_state_dict(mapped, strict=True)
    if not policy.normalizer.image_keys_are_identity():
        raise ReleaseCheckpointError(f"{ckpt.path}: the image normaliser is not the identity; not supported")
    return policy.eval(), cfg, acc, notes


def import_release_checkpoint(
    path: str | os.PathLike, out: str | os.PathLike, robot: RobotDescription, which: str = "ema_model"
) -> ImportResult:
    """Read, map and verify, then write ``out`` in panoptes' checkpoint format."""
    from panoptes.training.checkpoint import CHECKPOINT_KEY, checkpoint_metadata

    ckpt = read_release_checkpoint(path)
    policy, cfg, acc, notes = build_release_policy(ckpt, robot, which)
    meta = checkpoint_metadata(cfg, robot, policy, None)
    meta["imported_from"] = {"path": str(ckpt.path), "state_dict": which, "global_step": ckpt.global_step}
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    payload = {"state_dict": {f"policy.{k}": v for k, v in policy.state_dict().items()}, CHECKPOINT_KEY: meta}
    tmp = out.with_name(f".{out.name}.tmp")
    torch.save(payload, tmp)
    os.replace(tmp, out)
    return ImportResult(
        out=out, accounting=acc, which=which, notes=notes, global_step=ckpt.global_step, epoch=ckpt.epoch
    )
