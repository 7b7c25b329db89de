"""``ReleasePolicy``: the RoboPanoptes release's network, so the authors' weights run in panoptes.

Registered as ``policy.arch: robopanoptes-release`` (``panoptes.policy.archs``). It reproduces the
released ``DiffusionTransformerTimmPolicy`` as docs/formats.md §2.4-2.6 describe it, defects included,
because the weights were trained with them:

- **Inputs as trained:** BGR frames, ImageNet mean/std (the ``release-vit-b16`` encoder's spec); joints
  in servo radians (model + pi); camera poses with the 6-D rotation flattened interleaved
  ``[R00, R01, R10, R11, R20, R21]``; the release's per-dimension min-max normaliser (its own keys).
- **Token layout and pairing:** memory token j < T_o*N is ``[img | pos | ori]`` where the image is camera
  ``S[j // T_o]`` at step ``j % T_o`` (S = cameras in the lexicographic order of their ``camera{i}_rgb``
  keys) but the pose is camera ``j % N`` at step ``j // N``: for the paper's 21 cameras only tokens 0
  and 18 pair an image with its own pose. Then T_o joint tokens; ``cond_pos_emb`` is added to all.
- **Time token:** sinusoidal, no learned layer, the release's last memory position. Here it is built by
  ``step_token`` (with ``cond_pos_emb``'s last row) and put first: cross-attention without masks does
  not depend on the order of its keys, so ``[time | memory]`` computes what ``[memory | time]`` did, and
  panoptes' cached-K/V denoiser applies unchanged.
- **Not reproduced:** the release colour-jitters at inference too (a random perturbation per call); this
  policy does not. A failed camera (``camera_valid`` False) is fed as a black frame, the way the
  release's blink training showed it, with its pose kept; nothing is masked (the release had no mask).

How the equivalence was verified (tests/test_interop_checkpoint.py): a checkpoint is built in the
release's layout from docs/formats.md's key table (random values; torch.save with dill, an OmegaConf cfg) and
imported; an independent re-derivation of the release's forward pass from docs/formats.md
(tests/release_reference.py: images stacked per ``camera{i}_rgb`` key in sorted order with time inside, the
ViT built as the release builds it, ``timm.create_model`` of the model name in the checkpoint's cfg, and a
torch decoder, both loaded from the raw release keys, the time token appended last, MuJoCo's camera poses in
the stored interleaved layout, diffusers' DDIM) gets the release's inputs (BGR floats, servo radians); this
policy gets panoptes' (RGB uint8, model radians, its own FK). The memory tokens agree
to 2e-5 and the sampled actions, with the same noise, to 1e-4, through ``predict_action`` and through
``InferenceEngine`` (exact and cached-K/V paths); with panoptes' own pairing the tokens differ by 0.08.
Not yet checked against a checkpoint written by the authors' code (none was reachable here).

The decoder is panoptes' ``DiffusionTransformer`` (the same pre-norm GELU decoder layers as ``nn.TransformerDecoder``,
input embedding plus learned positions, final norm and head); the release's key names are mapped onto
it by ``panoptes.interop.release_checkpoint``.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import nn

from panoptes.config import ExperimentConfig
from panoptes.encoders.base import VisionEncoder, build_encoder
from panoptes.keys import CAMERA_VALID, FEATURES, IMAGES, JOINTS, PolicyObservation
from panoptes.policy.schedulers import build_noise_scheduler, denoise_from_noise
from panoptes.policy.tokens import SinusoidalEmbedding
from panoptes.policy.transformer import DiffusionTransformer
from panoptes.robot.description import RobotDescription
from panoptes.robot.kinematics import CameraKinematics

SERVO_OFFSET = math.pi  # servo angle = model angle + pi (docs/formats.md §1.5)
RELEASE_ACTION = "action"  # not a key: the release normaliser's name (docs/formats.md §2.4), not panoptes.keys.ACTION
TO_INTERLEAVED = [0, 3, 1, 4, 2, 5]  # ours [R00, R10, R20, R01, R11, R21] -> release [R00, R01, R10, R11, R20, R21]


# The release's camera{i}_rgb -> camera name (docs/formats.md §1.4: stored index = docs/robot.md policy index).
RELEASE_CAMERAS: tuple[str, ...] = (
    *("head_tip", "head_front", "head_back", "head_left", "head_right"),
    *("link8_side1", "link6_side1", "link4_side1", "link2_side1"),
    *("link8_side0", "link6_side0", "link4_side0", "link2_side0"),
    *("link7_side0", "link5_side0", "link3_side0", "link1_side0"),
    *("link7_side1", "link5_side1", "link3_side1", "link1_side1"),
)


def image_key(i: int) -> str:
    return f"camera{i}_rgb"


def lexicographic_camera_order(n: int) -> list[int]:
    """The order the release stacked its images in: sorted ``camera{i}_rgb`` keys, [0, 10, 11, ..., 1, 20, 2, ...]."""
    return sorted(range(n), key=image_key)


def normalizer_dims(n_joints: int, n_cameras: int) -> dict[str, int]:
    """The release normaliser's keys, in its order, with their flat widths (docs/formats.md §2.4)."""
    dims = {RELEASE_ACTION: n_joints, "joint_pos": n_joints, "camera_pos": 3 * n_cameras, "camera_ori": 6 * n_cameras}
    return dims | {image_key(i): 1 for i in range(n_cameras)}


class ReleaseNormalizer(nn.Module):
    """The release's ``LinearNormalizer`` state: ``params_dict.<key>.{offset, scale}`` and
    ``.input_stats.{max, mean, min, std}``; ``normalize(x) = x * scale + offset`` per flat dimension."""

    def __init__(self, dims: dict[str, int]) -> None:
        super().__init__()

        def frozen(value: torch.Tensor) -> nn.Parameter:
            return nn.Parameter(value, requires_grad=False)

        self.params_dict = nn.ParameterDict(
            {
                key: nn.ParameterDict(
                    {
                        "offset": frozen(torch.zeros(d)),
                        "scale": frozen(torch.ones(d)),
                        "input_stats": nn.ParameterDict(
                            {s: frozen(torch.zeros(d)) for s in ("max", "mean", "min", "std")}
                        ),
                    }
                )
                for key, d in dims.items()
            }
        )

    def normalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        p = self.params_dict[key]
        return x * p["scale"] + p["offset"]

    def unnormalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        p = self.params_dict[key]
        return (x - p["offset"]) / p["scale"]

    def image_keys_are_identity(self) -> bool:
        return all(
            bool((p["scale"] == 1).all() and (p["offset"] == 0).all())
            for k, p in self.params_dict.items()
            if k.endswith("_rgb")
        )


class ReleaseStepToken(nn.Module):
    """(B,) denoising steps -> (B, 1, d): the release's sinusoidal time embedding (sin first, no learned
    layer) plus its position embedding, the last row of ``cond_pos_emb`` (which holds every memory position)."""

    def __init__(self, d_model: int, n_positions: int) -> None:
        super().__init__()
        self.embed = SinusoidalEmbedding(d_model)
        self.cond_pos_emb = nn.Parameter(torch.zeros(1, n_positions, d_model))

    def forward(self, steps: torch.Tensor) -> torch.Tensor:
        return (self.embed(steps) + self.cond_pos_emb[0, -1]).unsqueeze(1)


class ReleasePolicy(nn.Module):
    def __init__(self, cfg: ExperimentConfig, robot: RobotDescription) -> None:
        super().__init__()
        self.cfg = cfg
        self.camera_names = list(RELEASE_CAMERAS)
        for name in self.camera_names:
            robot.camera(name)  # raises with the robot's cameras
        self.n_cameras = N = len(self.camera_names)
        self.n_joints = J = robot.n_joints
        p = cfg.policy
        self.T_o, self.T_p, self.T_a = p.T_o, p.T_p, p.T_a
        self.description_id = robot.description_id
        d = p.d_model
        if d % 4:
            raise ValueError(f"policy.d_model must be divisible by 4 for the release's token split, got {d}")
        self.encoder: VisionEncoder = build_encoder(cfg.encoder, center_crop=cfg.observation.center_crop)
        self.kinematics = CameraKinematics(robot, self.camera_names)
        self.image_proj = nn.Linear(self.encoder.spec.feature_dim, d // 2)  # key_projection_map.camera0_rgb
        self.pos_proj = nn.Linear(3, d // 4)
        self.ori_proj = nn.Linear(6, d // 4)
        self.joint_proj = nn.Linear(J, d)
        self.step_token = ReleaseStepToken(d, self.n_cond_tokens)
        self.transformer = DiffusionTransformer(
            action_dim=J,
            horizon=self.T_p,
            d_model=d,
            n_heads=p.n_heads,
            n_layers=p.n_layers,
            d_ff=p.d_ff,
            dropout=p.dropout,
        )
        self.normalizer = ReleaseNormalizer(normalizer_dims(J, N))
        self.noise_scheduler = build_noise_scheduler(cfg.diffusion)
        order = torch.tensor(lexicographic_camera_order(N))
        self.register_buffer("image_order", order, persistent=False)

    # ---- facts --------------------------------------------------------------------------------------
    @property
    def n_cond_tokens(self) -> int:
        """T_o * N camera tokens + T_o joint tokens + the time token (45 for the release)."""
        return self.T_o * self.n_cameras + self.T_o + 1

    @property
    def device(self) -> torch.device:
        return self.transformer.head.weight.device

    def parameter_counts(self) -> tuple[int, int]:
        trainable = sum(q.numel() for q in self.parameters() if q.requires_grad)
        return trainable, sum(q.numel() for q in self.parameters()) - trainable

    def inference_steps(self, num_inference_steps: int | None = None) -> int:
        n = self.cfg.diffusion.inference_steps if num_inference_steps is None else num_inference_steps
        if not 1 <= n <= self.cfg.diffusion.train_steps:
            raise ValueError(f"num_inference_steps must be in [1, {self.cfg.diffusion.train_steps}], got {n}")
        return n

    # ---- observations -> memory ---------------------------------------------------------------------
    def image_features(self, images: torch.Tensor, train: bool = False) -> torch.Tensor:
        """uint8 RGB (..., H, W, 3) -> (..., F): resize, BGR + ImageNet normalisation, ViT class token."""
        if train:
            raise NotImplementedError("the release architecture is for running imported weights, not for training")
        lead = images.shape[:-3]
        x = self.encoder.normalize(self.encoder.resize(images.reshape(-1, *images.shape[-3:])))
        return self.encoder(x).reshape(*lead, -1)

    def release_poses(self, joints: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """model joints (B, T_o, J) -> positions (B, T_o, N, 3) and interleaved orientations (B, T_o, N, 6)."""
        poses = self.kinematics(joints)  # (B, T_o, N, 9), ours: column-major 6-D
        return poses[..., :3], poses[..., 3:][..., TO_INTERLEAVED]

    def observation_memory(self, obs: PolicyObservation) -> tuple[torch.Tensor, torch.Tensor]:
        """-> memory (B, T_o * N + T_o, d) in the release's token order, and an all-False mask."""
        device, T, N = self.device, self.T_o, self.n_cameras
        joints = obs[JOINTS].to(device=device, dtype=torch.float32)
        B = joints.shape[0]
        if joints.shape != (B, T, self.n_joints):
            raise ValueError(f"obs['joints'] must be (B, T_o={T}, J={self.n_joints}), got {tuple(joints.shape)}")
        if FEATURES in obs:
            features = obs[FEATURES].to(device=device, dtype=torch.float32)
        elif IMAGES in obs:
            features = self.image_features(obs[IMAGES])
        else:
            raise KeyError("observation needs 'images' (uint8 frames) or 'features'")
        if features.shape[:3] != (B, T, N):
            raise ValueError(f"features/images must be (B, T_o, N_cam={N}, ...), got {tuple(features.shape)}")
        valid = obs.get(CAMERA_VALID)
        if valid is not None:  # a failed camera looks like the release's blinked one: a black frame
            black = self.encoder.black_feature().to(features.dtype)
            features = torch.where(valid.to(device, torch.bool)[..., None], features, black)
        pos, ori = self.release_poses(joints)
        pos = self.normalizer.normalize("camera_pos", pos.reshape(B, T, 3 * N)).reshape(B, T, N, 3)
        ori = self.normalizer.normalize("camera_ori", ori.reshape(B, T, 6 * N)).reshape(B, T, N, 6)
        servo = self.normalizer.normalize("joint_pos", joints + SERVO_OFFSET)  # (B, T, J)

        img = self.image_proj(features)[:, :, self.image_order]  # (B, T, N, d/2), cameras in key order
        img = img.transpose(1, 2).reshape(B, N * T, -1)  # token j: camera S[j // T] at step j % T
        pos_tok = self.pos_proj(pos).reshape(B, T * N, -1)  # token j: camera j % N at step j // N
        ori_tok = self.ori_proj(ori).reshape(B, T * N, -1)
        cameras = torch.cat([img, pos_tok, ori_tok], dim=-1)  # (B, T * N, d)
        memory = torch.cat([cameras, self.joint_proj(servo)], dim=1)  # (B, T * N + T, d)
        memory = memory + self.step_token.cond_pos_emb[:, : memory.shape[1]]
        return memory, torch.zeros(memory.shape[:2], dtype=torch.bool, device=device)

    # ---- denoising ----------------------------------------------------------------------------------
    def denoise(
        self, sample: torch.Tensor, steps: torch.Tensor, memory: torch.Tensor, mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        """noisy normalised actions (B, T_p, J) at steps (B,) -> predicted noise (B, T_p, J). No mask."""
        return self.transformer(sample, torch.cat([self.step_token(steps), memory], dim=1), None)

    @torch.no_grad()
    def sample_actions(
        self,
        memory: torch.Tensor,
        mask: torch.Tensor,
        num_inference_steps: int | None = None,
        generator: torch.Generator | None = None,
        denoise: Callable[..., torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """DDIM from N(0, I) (the release's 16 steps by default) -> (B, T_p, J) model radians."""
        denoise = self.denoise if denoise is None else denoise
        shape = (memory.shape[0], self.T_p, self.n_joints)
        sample = denoise_from_noise(
            self.noise_scheduler, self.inference_steps(num_inference_steps), shape, denoise, memory, mask, generator
        )
        return self.normalizer.unnormalize(RELEASE_ACTION, sample) - SERVO_OFFSET

    @torch.no_grad()
    def predict_action(
        self,
        obs: PolicyObservation,
        num_inference_steps: int | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        n_steps = self.inference_steps(num_inference_steps)
        memory, mask = self.observation_memory(obs)
        return self.sample_actions(memory, mask, num_inference_steps=n_steps, generator=generator)

    def forward(self, obs: PolicyObservation) -> torch.Tensor:
        return self.predict_action(obs)
