"""Typed experiment configuration, read from declarative YAML deltas.

An experiment file names the file(s) it ``inherit``s from (relative paths) and overrides only what
differs; ``load_experiment`` deep-merges the chain, applies ``key.sub=value`` command-line overrides
and builds the typed ``ExperimentConfig``. Unknown keys and bad values raise with the good ones listed.
Catalogue choices (encoder, pose encoding, observation variant, task, robot) are checked against
their registries when the config is read.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from enum import Enum, StrEnum
from pathlib import Path
from typing import Any

import yaml

from panoptes.errors import ConfigError, MissingFileError, on_path


class BlinkMode(StrEnum):
    MASK = "mask"  # attention key-padding mask: the runtime's input for a failed camera
    BLACK = "black"  # the paper's black-image dropout (pose token kept)


class SchedulerKind(StrEnum):
    DDIM = "ddim"
    DDPM = "ddpm"


class BetaSchedule(StrEnum):  # diffusers' names
    LINEAR = "linear"
    SCALED_LINEAR = "scaled_linear"
    SQUAREDCOS_CAP_V2 = "squaredcos_cap_v2"


class PredictionType(StrEnum):  # what the denoiser regresses (diffusers' names)
    EPSILON = "epsilon"
    SAMPLE = "sample"
    V_PREDICTION = "v_prediction"


class LRSchedule(StrEnum):
    COSINE = "cosine"
    CONSTANT = "constant"  # after the warm-up


class FeaturePrecision(StrEnum):  # encoder precision while building the feature cache
    FP32 = "fp32"
    BF16 = "bf16"  # autocast
    AUTO = "auto"  # bf16 on a CPU with AMX-BF16 (panoptes.cpu), fp32 elsewhere; the cache key holds the result


E = typing.TypeVar("E", bound=Enum)


def _enum(cls: type[E], value: Any, what: str) -> E:
    """``value`` as a member of the closed set ``cls``; anything else raises with the good values listed."""
    try:
        return cls(value)
    except ValueError:
        raise ConfigError(f"{what} must be one of {[m.value for m in cls]}, got {value!r}") from None


@dataclass(kw_only=True)
class EncoderConfig:
    name: str = "clip-vit-b16"
    frozen: bool = True
    weights: str | None = None  # local weights file, or "random"; see each encoder's docs for the env variable
    input_size: int | None = None  # override the encoder spec's input size (smaller = faster CPU runs)
    timm_model: str | None = None  # release-vit only: the timm architecture the release's cfg names

    def __post_init__(self) -> None:
        if self.input_size is not None and self.input_size < 1:
            raise ConfigError(f"encoder.input_size must be a positive integer or null, got {self.input_size}")


@dataclass(kw_only=True)
class ObservationConfig:
    variant: str = "whole-body"
    center_crop: bool = True  # square centre crop before resizing (the release crops 640x480 to 480x480)


@dataclass(kw_only=True)
class JitterConfig:
    enabled: bool = True
    brightness: float = 0.3
    contrast: float = 0.4
    saturation: float = 0.5
    hue: float = 0.08

    def __post_init__(self) -> None:
        for k in ("brightness", "contrast", "saturation"):
            if getattr(self, k) < 0:
                raise ConfigError(f"jitter.{k} must be >= 0, got {getattr(self, k)}")
        if not 0 <= self.hue <= 0.5:
            raise ConfigError(f"jitter.hue must be in [0, 0.5], got {self.hue}")


@dataclass(kw_only=True)
class PoseConfig:
    name: str = "view-linear"


@dataclass(kw_only=True)
class PolicyConfig:
    T_o: int = 2
    T_p: int = 16
    T_a: int = 8
    n_layers: int = 7
    d_model: int = 768
    n_heads: int = 8
    d_ff: int = 3072
    dropout: float = 0.1
    image_dim: int = 384  # image-feature projection; d_model - image_dim is the pose encoding's width
    arch: str = "whole-body"  # registered policy architecture (panoptes.policy.archs)

    def __post_init__(self) -> None:
        if not (1 <= self.T_a <= self.T_p):
            raise ConfigError(f"policy.T_a must be in [1, T_p={self.T_p}], got {self.T_a}")
        if self.T_o < 1:
            raise ConfigError(f"policy.T_o must be >= 1, got {self.T_o}")
        for k in ("n_layers", "d_model", "n_heads", "d_ff"):
            if getattr(self, k) < 1:
                raise ConfigError(f"policy.{k} must be >= 1, got {getattr(self, k)}")
        if not 0 <= self.dropout < 1:
            raise ConfigError(f"policy.dropout must be in [0, 1), got {self.dropout}")
        if self.d_model % self.n_heads:
            raise ConfigError(f"policy.d_model ({self.d_model}) must be divisible by n_heads ({self.n_heads})")
        if not 0 < self.image_dim < self.d_model:
            raise ConfigError(f"policy.image_dim must be in (0, d_model={self.d_model}), got {self.image_dim}")


@dataclass(kw_only=True)
class DiffusionConfig:
    scheduler: SchedulerKind = SchedulerKind.DDIM
    train_steps: int = 50
    inference_steps: int = 16
    beta_schedule: BetaSchedule = BetaSchedule.SQUAREDCOS_CAP_V2
    prediction_type: PredictionType = PredictionType.EPSILON
    clip_sample: bool = True
    input_perturbation: float = 0.1

    def __post_init__(self) -> None:
        self.scheduler = _enum(SchedulerKind, self.scheduler, "diffusion.scheduler")
        self.beta_schedule = _enum(BetaSchedule, self.beta_schedule, "diffusion.beta_schedule")
        self.prediction_type = _enum(PredictionType, self.prediction_type, "diffusion.prediction_type")
        if not self.input_perturbation >= 0:
            raise ConfigError(f"diffusion.input_perturbation must be >= 0, got {self.input_perturbation}")
        if not 1 <= self.inference_steps <= self.train_steps:
            raise ConfigError(
                f"diffusion.inference_steps must be in [1, train_steps={self.train_steps}], got {self.inference_steps}"
            )


@dataclass(kw_only=True)
class BlinkConfig:
    p: float = 0.05  # per camera, per observation step
    mode: BlinkMode = BlinkMode.MASK

    def __post_init__(self) -> None:
        self.mode = _enum(BlinkMode, self.mode, "blink.mode")
        if not 0 <= self.p < 1:
            raise ConfigError(f"blink.p must be in [0, 1), got {self.p}")


@dataclass(kw_only=True)
class OptimConfig:
    lr: float = 3e-4
    betas: tuple[float, float] = (0.95, 0.999)
    weight_decay: float = 1e-6
    warmup_steps: int = 2000
    schedule: LRSchedule = LRSchedule.COSINE

    def __post_init__(self) -> None:
        self.betas = tuple(float(b) for b in self.betas)
        self.schedule = _enum(LRSchedule, self.schedule, "optim.schedule")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ConfigError(f"optim.lr must be a positive number, got {self.lr}")
        if len(self.betas) != 2 or not all(0 <= b < 1 for b in self.betas):
            raise ConfigError(f"optim.betas must be two numbers in [0, 1), got {list(self.betas)}")
        if not (math.isfinite(self.weight_decay) and self.weight_decay >= 0):
            raise ConfigError(f"optim.weight_decay must be >= 0, got {self.weight_decay}")
        if self.warmup_steps < 0:
            raise ConfigError(f"optim.warmup_steps must be >= 0, got {self.warmup_steps}")


@dataclass(kw_only=True)
class EMAConfig:
    enabled: bool = True
    power: float = 0.75
    max_decay: float = 0.9999

    def __post_init__(self) -> None:
        if not self.power > 0 or not 0 < self.max_decay < 1:
            raise ConfigError(f"ema.power must be > 0 and ema.max_decay in (0, 1), got {self.power}, {self.max_decay}")


@dataclass(kw_only=True)
class DataConfig:
    path: str = "data/sweep"
    batch_size: int = 32
    num_workers: int = 2
    decode_batch: int = 8  # steps read and decoded (and encoded, for the feature cache) together inside a worker
    shuffle_buffer: int = 256  # windows per worker; holds up to T_o x shuffle_buffer x N_cam x H x W x 3 bytes
    feature_cache: bool = False  # precompute frozen-encoder features once, train on feature shards
    cache_dir: str | None = None  # default: <data.path>/features
    skip_corrupt: bool = False  # skip and count corrupt samples instead of raising
    pad_after: int | None = None  # most actions padded at an episode's end; None: policy.T_a - 1 (Diffusion Policy)
    feature_precision: FeaturePrecision = FeaturePrecision.FP32  # encoder precision when building the cache
    feature_jitter_variants: int = 0  # colour-jittered copies per frame in the cache (train episodes); 0: clean only

    def __post_init__(self) -> None:
        if self.batch_size < 1:
            raise ConfigError(f"data.batch_size must be >= 1, got {self.batch_size}")
        for k in ("num_workers", "shuffle_buffer", "feature_jitter_variants"):
            if getattr(self, k) < 0:
                raise ConfigError(f"data.{k} must be >= 0, got {getattr(self, k)}")
        if self.decode_batch < 1:
            raise ConfigError(f"data.decode_batch must be >= 1, got {self.decode_batch}")
        if self.pad_after is not None and self.pad_after < 0:
            raise ConfigError(f"data.pad_after must be >= 0 or null, got {self.pad_after}")
        self.feature_precision = _enum(FeaturePrecision, self.feature_precision, "data.feature_precision")


@dataclass(kw_only=True)
class TrainConfig:
    max_epochs: int = 100
    max_steps: int = -1
    max_minutes: float | None = None  # wall-clock budget of the fit (Lightning's Timer); None: no limit
    seed: int = 0
    accelerator: str = "auto"
    devices: int | str = "auto"
    strategy: str = "auto"
    num_nodes: int = 1
    precision: str = "32-true"
    limit_val_batches: int | float = 1.0
    val_every_n_epochs: int = 1
    log_every_n_steps: int = 10
    gradient_clip: float | None = None
    progress_bar: bool = True
    # a resume point (checkpoints/resume.ckpt) every this many steps, besides each epoch's end; null: epochs only
    checkpoint_every_n_steps: int | None = 100

    def __post_init__(self) -> None:
        if self.max_minutes is not None and not self.max_minutes > 0:
            raise ConfigError(f"train.max_minutes must be > 0 or null, got {self.max_minutes}")
        if self.checkpoint_every_n_steps is not None and self.checkpoint_every_n_steps < 1:
            raise ConfigError(
                f"train.checkpoint_every_n_steps must be >= 1 or null, got {self.checkpoint_every_n_steps}"
            )


@dataclass(kw_only=True)
class TrackingConfig:
    enabled: bool = True
    uri: str = "sqlite:///mlflow.db"
    experiment: str = "panoptes"
    run_name: str | None = None


@dataclass(kw_only=True)
class ClosedLoopConfig:
    """Closed-loop evaluation in the simulator between epochs (panoptes.sim.closed_loop.ClosedLoopEval):
    a few seeded episodes per scenario every ``every_n_epochs`` epochs and after the last one; logs
    ``eval/score/<scenario>`` and keeps ``best-closed-loop.ckpt`` beside ``last.ckpt``."""

    enabled: bool = False
    every_n_epochs: int = 5
    every_n_steps: int | None = None  # evaluate every this many optimiser steps instead of by epochs
    episodes: int = 2
    scenarios: tuple[str, ...] = ("nominal",)
    task: str | None = None  # the simulator task; default the experiment's task
    seed: int = 200_000  # episode k uses seed + k: apart from collection's and `sim eval`'s seeds
    size: int = 96  # render side in pixels
    task_overrides: dict[str, Any] = field(default_factory=dict)  # task options, e.g. {episode_seconds: 10}

    def __post_init__(self) -> None:
        if self.every_n_steps is not None and self.every_n_steps < 1:
            raise ConfigError(f"closed_loop.every_n_steps must be >= 1 or null, got {self.every_n_steps}")
        if self.every_n_epochs < 1 or self.episodes < 1 or not self.scenarios:
            raise ConfigError(
                f"closed_loop needs every_n_epochs >= 1, episodes >= 1 and at least one scenario, got "
                f"every_n_epochs={self.every_n_epochs}, episodes={self.episodes}, scenarios={self.scenarios}"
            )


@dataclass(kw_only=True)
class ExperimentConfig:
    name: str
    task: str = "sweep"
    robot: str = "robopanoptes"  # a registered robot, or a layout file (.yaml) loaded by path
    output_dir: str = "runs"
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    observation: ObservationConfig = field(default_factory=ObservationConfig)
    jitter: JitterConfig = field(default_factory=JitterConfig)
    pose: PoseConfig = field(default_factory=PoseConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    blink: BlinkConfig = field(default_factory=BlinkConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    ema: EMAConfig = field(default_factory=EMAConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    closed_loop: ClosedLoopConfig = field(default_factory=ClosedLoopConfig)

    def to_dict(self) -> dict[str, Any]:
        return to_plain(self)


# ---- building dataclasses from plain data ----------------------------------------------------------


def to_plain(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj):
        return {f.name: to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Enum):
        return obj.value
    if isinstance(obj, tuple | list):
        return [to_plain(x) for x in obj]
    return obj


def from_plain(cls: type, data: Any, where: str = "") -> Any:
    """Build dataclass ``cls`` from nested dicts; unknown keys raise with the valid ones listed."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where or cls.__name__} must be a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"unknown key(s) {unknown} in {where or 'the experiment'}; valid keys: {sorted(fields)}")
    kwargs = {}
    for name, value in data.items():
        hint = hints[name]
        sub = f"{where}.{name}" if where else name
        if dataclasses.is_dataclass(hint):
            kwargs[name] = from_plain(hint, value, sub)
        else:
            kwargs[name] = _coerce(hint, value, sub)
    try:
        return cls(**kwargs)
    except TypeError as e:
        raise ConfigError(f"{where or 'experiment'}: {e}") from None


def _coerce(hint: Any, value: Any, where: str) -> Any:
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(a, value, where)
            except ValueError as e:
                errors.append(str(e))
        raise ConfigError(f"{where}: {value!r} fits none of {hint}: " + "; ".join(errors))
    if isinstance(hint, type) and issubclass(hint, Enum):
        return _enum(hint, value, where)
    if origin is tuple:
        return tuple(value)
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} must be true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} must be an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where} must be a number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} must be a string, got {value!r}")
        return value
    return value


# ---- YAML deltas -------------------------------------------------------------------------------------


def deep_merge(base: dict, delta: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in delta.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def read_yaml_file(path: Path, what: str) -> Any:
    """``yaml.safe_load`` of a file; a syntax error names the file and line, and a file with no
    content (empty, or comments only) is refused: it would silently mean "all the defaults"."""
    try:
        with on_path(path, f"read the {what}", hint="give a YAML file, e.g. experiments/sweep/whole_body.yaml"):
            text = path.read_text()
        data = yaml.safe_load(text)
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        where = f"{path}:{mark.line + 1}:{mark.column + 1}" if mark else str(path)
        context = ""
        if e.context and e.context_mark and e.problem_mark and e.context_mark.line != e.problem_mark.line:
            context = f" ({e.context} at line {e.context_mark.line + 1}, column {e.context_mark.column + 1})"
        raise ConfigError(
            f"{where}: YAML syntax error: {e.problem or e.context}{context}", hint=f"fix {path.name} near that line"
        ) from None
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not readable as YAML ({e})") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text file; give a YAML {what}") from None
    if data is None:
        raise ConfigError(
            f"{what} {path} is empty (or holds only comments)",
            hint="an experiment file holds at least `inherit: ../base.yaml` and the keys it changes",
        )
    return data


def read_layers(path: str | Path, _seen: tuple[Path, ...] = ()) -> list[tuple[Path, dict]]:
    """The inheritance chain of an experiment file as ``(file, delta)`` layers in merge order.

    ``inherit`` names parent files (merged first, in order). ``profile`` names files merged right after
    the root of the chain (``base.yaml``) and before every delta, so a compute profile such as
    ``cpu.yaml`` shrinks the model without overriding what a variant changes (its encoder, say).
    """
    path = Path(path).resolve()
    if not path.exists():
        raise MissingFileError(
            f"experiment file {path} does not exist", hint="the experiments are under experiments/<task>/<variant>.yaml"
        )
    if path in _seen:
        raise ConfigError(f"experiment inheritance loops: {' -> '.join(map(str, (*_seen, path)))}")
    data = read_yaml_file(path, "experiment file")
    if not isinstance(data, dict):
        raise ConfigError(f"{path} must hold a mapping at the top level")
    parents = data.pop("inherit", [])
    parents = [parents] if isinstance(parents, str) else parents
    profiles = data.pop("profile", [])
    profiles = [profiles] if isinstance(profiles, str) else profiles
    layers: list[tuple[Path, dict]] = []
    for parent in parents:
        for layer in read_layers(path.parent / parent, (*_seen, path)):
            if layer[0] not in [p for p, _ in layers]:
                layers.append(layer)
    profile_layers = [layer for prof in profiles for layer in read_layers(path.parent / prof, (*_seen, path))]
    profile_layers = [pl for pl in profile_layers if pl[0] not in [p for p, _ in layers]]
    layers = layers[:1] + profile_layers + layers[1:] if layers else profile_layers
    layers.append((path, data))
    return layers


def read_yaml_chain(path: str | Path, profiles: list[str | Path] = ()) -> dict:
    layers = read_layers(path)
    extra = [layer for prof in profiles for layer in read_layers(prof) if layer[0] not in [p for p, _ in layers]]
    layers = layers[:1] + extra + layers[1:]
    merged: dict = {}
    for _, delta in layers:
        merged = deep_merge(merged, delta)
    return merged


def apply_overrides(data: dict, overrides: list[str]) -> dict:
    """``["policy.T_a=4", "data.path=/tmp/x"]`` -> merged; values are parsed as YAML scalars."""
    data = copy.deepcopy(data)
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} must look like key.sub=value")
        key, raw = item.split("=", 1)
        node = data
        parts = key.strip().split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {item!r}: {p!r} is not a section")
        try:
            node[parts[-1]] = yaml.safe_load(raw)
        except yaml.YAMLError as e:
            problem = getattr(e, "problem", None) or type(e).__name__
            raise ConfigError(f"override {item!r}: the value is not valid YAML ({problem}); quote it") from None
    return data


def load_experiment(
    path: str | Path,
    overrides: list[str] | None = None,
    check_names: bool = True,
    profiles: list[str | Path] = (),
) -> ExperimentConfig:
    data = apply_overrides(read_yaml_chain(path, profiles), overrides or [])
    data.setdefault("name", Path(path).stem)
    cfg = from_plain(ExperimentConfig, data)
    if check_names:
        check_catalogue_names(cfg)
    return cfg


def experiment_from_dict(data: dict) -> ExperimentConfig:
    return from_plain(ExperimentConfig, data)


def check_catalogue_names(cfg: ExperimentConfig) -> None:
    """Every name chosen from a catalogue must be registered; the registries say which are."""
    from panoptes import catalogue

    catalogue.encoders.get(cfg.encoder.name)
    catalogue.pose_encodings.get(cfg.pose.name)
    catalogue.observations.get(cfg.observation.variant)
    catalogue.tasks.get(cfg.task)
    if cfg.robot.endswith((".yaml", ".yml")):  # a robot layout file (panoptes.robot.layout), loaded by path
        if not Path(cfg.robot).is_file():
            raise MissingFileError(
                f"robot layout {cfg.robot} does not exist (robot: a registered name or a .yaml file)"
            )
    else:
        catalogue.robots.get(cfg.robot)
    catalogue.policies.get(cfg.policy.arch)
