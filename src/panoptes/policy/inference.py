"""The inference engine: raw frames -> an action chunk, as fast as the machine allows.

``InferenceEngine(policy)`` has the runner's ``ChunkPolicy`` shape (``predict_action(obs)``,
``camera_names``, ``T_o``, ``T_p``, ``T_a``), so it drops in wherever a ``WholeBodyPolicy`` runs. What
it does differently from ``WholeBodyPolicy.predict_action``:

- **Rolling feature cache.** Encoder features are kept for the last few observation steps, keyed by
  the step's frames themselves (bitwise equality of the uint8 images of every camera): step t-1 of
  this call was step t of the previous one, so a control step encodes N_cam images, not T_o x N_cam.
  Keying on content rather than on a timestamp cannot reuse a stale entry: a step whose frames differ
  in one pixel is encoded again. The padding of the first call (oldest step repeated) is encoded once.
- **One batch.** Every image still to be encoded (all cameras of all new steps) goes through the
  encoder in one call. No colour jitter or other augmentation runs at inference.
- **bf16 autocast** where it pays: on CUDA; on CPUs with AMX (``amx_bf16`` in /proc/cpuinfo) for the
  encoder, and for the decoder when it is at least ``BF16_DECODER_MIN_WIDTH`` wide. The sampling loop
  runs under ``no_grad`` rather than ``inference_mode``: autocast keeps its cast weights between the
  denoiser calls only outside inference mode.
- **A faster denoiser on CPUs** (``policy.denoiser.CachedKVDenoiser``): the cross-attention keys and
  values of the observation memory are projected once a chunk, not once a denoising step; and
  convolutional encoders run on channels-last tensors.
- **torch.compile** of the encoder and/or the denoising step (``compile=("encoder", "denoiser")``), and **CUDA graphs** for the denoiser on a GPU
  (``cuda_graphs``; never built on a CPU).
- The number of DDIM steps is settable per engine and per call.

``exact=True`` (fp32, the decoder's own modules, NCHW, no compile) is bitwise the policy's own
``predict_action`` for a fixed generator (``tests/test_inference_cache.py``): the same memory, the same
sampling loop (``WholeBodyPolicy.sample_actions``), and encoders give each image the same features
whatever else is in its batch. Off the exact mode, fp32 differs by float rounding (about 1e-6) and
bf16 by its own rounding; ``panoptes bench inference --baseline`` reports the largest action difference.

It lives beside the policy, not in ``runtime``: it reads the policy's internals (its encoder, memory,
step token and transformer), and the runner only sees its ``ChunkPolicy`` shape.
"""

from __future__ import annotations

import copy
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np
import torch
from torch import nn

from panoptes.cpu import has_amx_bf16
from panoptes.keys import FEATURES, IMAGES
from panoptes.policy.denoiser import CachedKVDenoiser


class Precision(StrEnum):
    AUTO = "auto"  # bf16 where it is faster (see ``use_bf16``), fp32 elsewhere
    FP32 = "fp32"
    BF16 = "bf16"


# At batch 1 on this AMX CPU, bf16 autocast makes the paper's 768-wide decoder 1.2-1.8x faster but a
# 256-wide one 1.1-1.3x slower (casting costs more than the small products save; measured here).
BF16_DECODER_MIN_WIDTH = 512
STATS_KEPT = 10_000  # per-call timings kept (a deployment runs for hours)
COMPILABLE = ("encoder", "denoiser")


@dataclass(frozen=True, kw_only=True)
class InferenceConfig:
    precision: Precision = Precision.AUTO
    num_inference_steps: int | None = None  # None: the policy's diffusion.inference_steps
    feature_cache: bool = True  # reuse the encoder features of steps seen before
    cache_steps: int | None = None  # steps kept; default T_o + 1 (room for one prefetched step)
    exact: bool = False  # bitwise the naive path: fp32, the decoder modules as they are, no compile
    # Parts to torch.compile: "encoder", "denoiser". Measured here (1 thread, bf16 encoder): the
    # paper's ViT 1.4x faster; the denoiser 1.2x faster at 256 wide in fp32, 1.6x slower at 768 in bf16.
    compile: tuple[str, ...] = ()
    cuda_graphs: bool = True  # replay the denoiser from a CUDA graph (CUDA only)
    # bf16 encoder on a CPU: a copy with bf16 matrices and QuickGELU folded into SiLU
    # (``prepare_bf16_encoder``); False keeps the policy's encoder under autocast as it is.
    prepare_encoder: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "precision", Precision(self.precision))
        if self.num_inference_steps is not None and self.num_inference_steps < 1:
            raise ValueError(f"num_inference_steps must be >= 1 or None, got {self.num_inference_steps}")
        if self.cache_steps is not None and self.cache_steps < 1:
            raise ValueError(f"cache_steps must be >= 1 or None, got {self.cache_steps}")
        if isinstance(self.compile, str):
            object.__setattr__(self, "compile", tuple(p for p in self.compile.split(",") if p))
        unknown = sorted(set(self.compile) - set(COMPILABLE))
        if unknown:
            raise ValueError(f"compile parts must be among {list(COMPILABLE)}, got {unknown}")
        if self.exact and (self.precision is Precision.BF16 or self.compile):
            raise ValueError(
                f"exact=True means fp32 without compile; got precision={self.precision.value}, compile={self.compile}"
            )


def use_bf16(precision: Precision | str, device: torch.device, width: int | None = None) -> bool:
    """Whether a part runs under bf16 autocast. ``auto``: on CUDA; on an AMX CPU for the encoder
    (``width=None``) and for decoders at least ``BF16_DECODER_MIN_WIDTH`` wide."""
    precision = Precision(precision)
    if precision is not Precision.AUTO:
        return precision is Precision.BF16
    if device.type == "cuda":
        return True
    if device.type != "cpu" or not has_amx_bf16():
        return False
    return width is None or width >= BF16_DECODER_MIN_WIDTH


def prepare_bf16_encoder(
    encoder: nn.Module, *, copy_first: bool = True, dtype: torch.dtype | None = torch.bfloat16
) -> tuple[nn.Module, int]:
    """A copy of ``encoder`` for bf16 inference on a CPU, and how many QuickGELU it folded.

    - Every ``nn.Linear`` and ``nn.Conv2d`` holds bf16 weights: under autocast a fp32 weight is cast
      at every call (86 M parameters for ViT-B/16, each forward); a bf16 one is used as it is. Norms,
      embeddings and the class token stay fp32, as autocast keeps them.
    - timm's ``Mlp`` with QuickGELU, ``fc2(h * sigmoid(1.702 h))`` with ``h = fc1(x)``, becomes
      ``fc2'(silu(fc1'(x)))`` with fc1 scaled by 1.702 and fc2 by 1 / 1.702: the same function (exact
      in real arithmetic), one fused elementwise kernel instead of three passes over the MLP's widest
      activation (measured here in eager bf16: the three took as long as all the matrix products).

    ``dtype=None`` folds without casting (the fold alone, for tests).
    """
    if copy_first:
        encoder = copy.deepcopy(encoder)
    folded = 0
    with torch.no_grad():
        for m in encoder.modules():
            fc1, act, fc2 = (getattr(m, k, None) for k in ("fc1", "act", "fc2"))
            if (
                isinstance(fc1, nn.Linear)
                and isinstance(fc2, nn.Linear)
                and type(act).__name__ == "QuickGELU"
                and isinstance(getattr(m, "drop1", nn.Identity()), nn.Dropout | nn.Identity)
                and isinstance(getattr(m, "norm", nn.Identity()), nn.Identity)
            ):
                fc1.weight.mul_(QUICKGELU_SCALE)
                if fc1.bias is not None:
                    fc1.bias.mul_(QUICKGELU_SCALE)
                fc2.weight.div_(QUICKGELU_SCALE)
                m.act = nn.SiLU()
                folded += 1
        for m in encoder.modules():
            if dtype is not None and isinstance(m, nn.Linear | nn.Conv2d):
                m.to(dtype)
    return encoder, folded


QUICKGELU_SCALE = 1.702  # QuickGELU(h) = h * sigmoid(1.702 h) = silu(1.702 h) / 1.702


@dataclass
class EngineStats:
    calls: int = 0
    steps_encoded: int = 0  # observation steps (each B x N_cam images) that went through the encoder
    steps_reused: int = 0  # steps taken from the feature cache
    images_encoded: int = 0
    encode_s: deque[float] = field(default_factory=lambda: deque(maxlen=STATS_KEPT))  # per call: features, memory
    denoise_s: deque[float] = field(default_factory=lambda: deque(maxlen=STATS_KEPT))  # per call: sampling loop


@dataclass(eq=False)  # identity, not tensor comparison
class _Entry:
    images: torch.Tensor  # (B, N, H, W, 3) uint8: the key
    features: torch.Tensor  # (B, N, F) float32


class InferenceEngine:
    """A ``WholeBodyPolicy`` wrapped for deployment. ``predict_action(obs)`` takes the policy's
    observation dict (``images`` uint8 (B, T_o, N, H, W, 3) or ``features``, ``camera_valid``,
    ``joints``; torch tensors or numpy arrays) and returns (B, T_p, J) model radians, float32, CPU.
    The policy is used read-only (never modified); the engine assumes its weights do not change."""

    def __init__(self, policy: nn.Module, config: InferenceConfig | None = None) -> None:
        self.policy = policy.eval()
        self.config = config or InferenceConfig()
        self.camera_names = list(policy.camera_names)
        self.T_o, self.T_p, self.T_a = policy.T_o, policy.T_p, policy.T_a
        self.n_joints = policy.n_joints
        self.num_inference_steps = policy.inference_steps(self.config.num_inference_steps)
        self.stats = EngineStats()
        self._cache: list[_Entry] = []
        self._capacity = self.config.cache_steps or self.T_o + 1
        self._lock = threading.Lock()
        device = policy.device
        exact = self.config.exact
        self.encoder_bf16 = not exact and use_bf16(self.config.precision, device)
        self.decoder_bf16 = not exact and use_bf16(self.config.precision, device, policy.cfg.policy.d_model)
        compile_parts = set(self.config.compile)
        self.graphs = self.config.cuda_graphs and device.type == "cuda" and "denoiser" not in compile_parts
        self.cached_kv = not exact and device.type != "cuda"  # on a GPU the graph replay is what pays
        # Convolutional encoders run 1.3-1.7x faster on channels-last tensors here (a copy: the policy
        # itself stays as it is).
        n_conv = sum(isinstance(m, nn.Conv2d) for m in policy.encoder.modules())
        self.channels_last = not exact and n_conv > 1  # a ViT's one patch-embedding conv does not count
        encoder = policy.encoder
        if self.channels_last:
            encoder = copy.deepcopy(encoder).to(memory_format=torch.channels_last)
        # bf16 on a CPU: the encoder's matrices cast once here, not at every call, and QuickGELU folded
        # into SiLU (see ``prepare_bf16_encoder``).
        self.encoder_prepared = self.config.prepare_encoder and self.encoder_bf16 and device.type == "cpu"
        self.folded_quickgelu = 0
        if self.encoder_prepared:
            encoder, self.folded_quickgelu = prepare_bf16_encoder(encoder, copy_first=not self.channels_last)
        self._encoder = encoder
        self._backbone: Callable[[torch.Tensor], torch.Tensor] = encoder
        self._denoise: Callable[..., torch.Tensor] = policy.denoise
        self._kv: CachedKVDenoiser | None = None
        if self.cached_kv:
            dtype = torch.bfloat16 if self.decoder_bf16 else None
            self._kv = CachedKVDenoiser(policy, dtype=dtype, compile="denoiser" in compile_parts)
        if "encoder" in compile_parts:
            self._backbone = torch.compile(encoder, dynamic=False)
        if "denoiser" in compile_parts and not self.cached_kv:
            self._denoise = torch.compile(policy.denoise, dynamic=False)
        self._graphs: dict[tuple, _DenoiseGraph] = {}

    # ---- facts ----------------------------------------------------------------------------------------
    @property
    def device(self) -> torch.device:
        return self.policy.device

    def describe(self) -> dict[str, Any]:
        return {
            "encoder_precision": "bf16" if self.encoder_bf16 else "fp32",
            "decoder_precision": "bf16" if self.decoder_bf16 else "fp32",
            "feature_cache": self.config.feature_cache,
            "exact": self.config.exact,
            "cached_kv_denoiser": self.cached_kv,
            "channels_last": self.channels_last,
            "encoder_prepared": (
                f"bf16 matrices, {self.folded_quickgelu} QuickGELU folded into SiLU" if self.encoder_prepared else False
            ),
            "compile": list(self.config.compile),
            "cuda_graphs": self.graphs,
            "num_inference_steps": self.num_inference_steps,
            "device": str(self.device),
        }

    def reset(self) -> None:
        """Forget cached features (call between episodes; stale entries are never reused anyway)."""
        with self._lock:
            self._cache.clear()

    # ---- the ChunkPolicy interface ----------------------------------------------------------------------
    def predict_action(
        self,
        obs: dict[str, Any],
        num_inference_steps: int | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        n_steps = self.policy.inference_steps(
            self.num_inference_steps if num_inference_steps is None else num_inference_steps
        )
        # Not inference_mode (the runner calls under it): autocast keeps its cast weights between the
        # denoiser calls only outside it (the paper's 16 steps: 0.41 s against 0.64 s, measured here).
        with self._lock, torch.inference_mode(False), torch.no_grad():
            obs = _as_tensors(obs)
            start = time.perf_counter()
            if FEATURES not in obs:
                features = self._features(obs[IMAGES])
                obs = {k: v for k, v in obs.items() if k != IMAGES} | {FEATURES: features}
            memory, mask = self.policy.observation_memory(obs)  # fp32: forward kinematics stays exact
            mid = time.perf_counter()
            with self._autocast(self.decoder_bf16):  # one context for all steps: the cast weights are reused
                actions = self.policy.sample_actions(
                    memory, mask, num_inference_steps=n_steps, generator=generator, denoise=self._denoiser(memory, mask)
                )
            actions = actions.float().cpu()
            end = time.perf_counter()
        self.stats.calls += 1
        self.stats.encode_s.append(mid - start)
        self.stats.denoise_s.append(end - mid)
        return actions

    def prefetch(self, obs: dict[str, Any]) -> None:
        """Encode the steps of ``obs`` not cached yet, without sampling: a caller with idle time (the
        observation tick before it asks for a chunk) makes the next ``predict_action`` encode less."""
        with self._lock, torch.inference_mode(False), torch.no_grad():
            self._features(_as_tensors(obs)[IMAGES])

    # ---- features -----------------------------------------------------------------------------------------
    def _autocast(self, enabled: bool):
        return torch.autocast(
            device_type=self.device.type,
            dtype=torch.bfloat16,
            enabled=enabled,
            cache_enabled=not self.graphs,  # a CUDA graph capture must not keep cast weights around
        )

    def _features(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 (B, T_o, N, H, W, 3) -> (B, T_o, N, F) float32, encoding only the steps not cached."""
        if images.dtype != torch.uint8 or images.ndim != 6:
            raise ValueError(
                f"obs['images'] must be uint8 (B, T_o, N_cam, H, W, 3), got {images.dtype} {tuple(images.shape)}"
            )
        B, T, N = images.shape[:3]
        if N != len(self.camera_names):
            raise ValueError(
                f"obs['images'] has {N} cameras, the policy expects {len(self.camera_names)}: {self.camera_names}"
            )
        found: list[torch.Tensor | None] = [None] * T
        missing: list[int] = []  # the first step of each distinct uncached content
        same_as: dict[int, int] = {}  # step -> an earlier step of this call with equal frames
        for t in range(T):
            step = images[:, t]
            entry = self._lookup(step) if self.config.feature_cache else None
            if entry is not None:
                found[t] = entry.features
                self._touch(entry)
                continue
            twin = next((m for m in missing if torch.equal(images[:, m], step)), None)
            if twin is None:
                missing.append(t)
            else:
                same_as[t] = twin
        if missing:
            new = self._encode(images[:, missing])  # (B, m, N, F), one encoder call
            for i, t in enumerate(missing):
                found[t] = new[:, i]
                if self.config.feature_cache:
                    self._insert(_Entry(images=images[:, t].clone(), features=new[:, i]))
        for t, twin in same_as.items():
            found[t] = found[twin]
        self.stats.steps_encoded += len(missing)
        self.stats.steps_reused += T - len(missing)
        self.stats.images_encoded += B * N * len(missing)
        return torch.stack(found, dim=1)  # (B, T_o, N, F)

    def _encode(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 (B, m, N, H, W, 3) -> (B, m, N, F) float32 in one encoder call, no augmentation."""
        encoder = self._encoder
        lead = images.shape[:3]
        x = encoder.normalize(encoder.resize(images.reshape(-1, *images.shape[-3:])))  # (B*m*N, 3, S, S)
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        with self._autocast(self.encoder_bf16):
            features = self._backbone(x)
        return features.float().reshape(*lead, -1)

    def _lookup(self, step: torch.Tensor) -> _Entry | None:
        for entry in reversed(self._cache):
            if entry.images.shape == step.shape and torch.equal(entry.images, step):
                return entry
        return None

    def _touch(self, entry: _Entry) -> None:
        self._cache.remove(entry)
        self._cache.append(entry)

    def _insert(self, entry: _Entry) -> None:
        self._cache.append(entry)
        del self._cache[: max(0, len(self._cache) - self._capacity)]

    # ---- the denoiser -------------------------------------------------------------------------------------
    def _denoiser(self, memory: torch.Tensor, mask: torch.Tensor) -> Callable[..., torch.Tensor]:
        if self.graphs:
            key = (tuple(memory.shape), memory.dtype, tuple(mask.shape))
            graph = self._graphs.get(key)
            if graph is None:
                graph = self._graphs[key] = _DenoiseGraph(self.policy.denoise, memory, mask, self.T_p, self.n_joints)
            graph.set_condition(memory, mask)
            return graph
        if self._kv is not None:
            return self._kv.bind(memory, mask)  # under the sampling loop's autocast
        return self._denoise


class _DenoiseGraph:
    """``policy.denoise`` captured once in a CUDA graph for fixed shapes, replayed for every step: the
    16 denoiser calls of a chunk cost 16 graph launches instead of thousands of kernel launches."""

    def __init__(
        self, denoise: Callable[..., torch.Tensor], memory: torch.Tensor, mask: torch.Tensor, T_p: int, J: int
    ):
        B, device = memory.shape[0], memory.device
        self.sample = torch.zeros(B, T_p, J, device=device)
        self.steps = torch.zeros(B, dtype=torch.long, device=device)
        self.memory = memory.clone()
        self.mask = mask.clone()
        stream = torch.cuda.Stream(device)
        stream.wait_stream(torch.cuda.current_stream(device))
        with torch.cuda.stream(stream):  # warm-up outside the graph (allocations, lazy init)
            for _ in range(2):
                denoise(self.sample, self.steps, self.memory, self.mask)
        torch.cuda.current_stream(device).wait_stream(stream)
        self.graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(self.graph):
            self.out = denoise(self.sample, self.steps, self.memory, self.mask)

    def set_condition(self, memory: torch.Tensor, mask: torch.Tensor) -> None:
        self.memory.copy_(memory)
        self.mask.copy_(mask)

    def __call__(
        self, sample: torch.Tensor, steps: torch.Tensor, memory: torch.Tensor, mask: torch.Tensor
    ) -> torch.Tensor:
        self.sample.copy_(sample)
        self.steps.copy_(steps)
        self.graph.replay()
        return self.out.clone()


def _as_tensors(obs: dict[str, Any]) -> dict[str, torch.Tensor]:
    out = {}
    for k, v in obs.items():
        if isinstance(v, np.ndarray):
            v = torch.from_numpy(np.ascontiguousarray(v))
        out[k] = v
    return out
