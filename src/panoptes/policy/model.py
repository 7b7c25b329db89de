"""``WholeBodyPolicy``: the paper's whole-body visuomotor diffusion policy, as a plain ``nn.Module``.

Observations (docs/contracts.md, ``panoptes.keys.PolicyObservation``): uint8 ``images`` (B, T_o, N, H, W, 3) or cached ``features``
(B, T_o, N, F), ``camera_valid`` (B, T_o, N) and raw ``joints`` (B, T_o, J). Camera poses come from
forward kinematics of those joints (or the description's fixed pose for static cameras), in the
observation variant's camera order, the same order as the images: token k is camera k at step t.

Flow: images -> ``image_features`` (one batched encoder call, jitter when training) -> camera tokens
(+ poses) and joint tokens -> memory -> the diffusion transformer denoises T_p actions in [-1, 1] ->
unnormalised joint targets (model radians). ``compute_loss`` is the training objective (blink and jitter
when ``.training``); ``predict_action`` samples with the configured diffusers scheduler.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from panoptes.config import BlinkMode, ExperimentConfig, PredictionType
from panoptes.data.statistics import NormalizerStats
from panoptes.encoders.base import VisionEncoder, build_encoder
from panoptes.keys import (
    ACTION,
    BLINK_RATE,
    CAMERA_VALID,
    FEATURES,
    IMAGES,
    JOINTS,
    LOSS,
    POSE,
    Batch,
    LossOutput,
    PolicyObservation,
)
from panoptes.observations import PoseSource, get_variant
from panoptes.policy.augment import colour_jitter
from panoptes.policy.blink import black_out_features, black_out_images, blink_mask
from panoptes.policy.normalizer import MinMaxNormalizer
from panoptes.policy.schedulers import build_noise_scheduler, denoise_from_noise
from panoptes.policy.tokens import DiffusionStepToken, ObservationTokens
from panoptes.policy.transformer import DiffusionTransformer, init_weights
from panoptes.pose.encodings import build_pose_encoding
from panoptes.robot.description import RobotDescription
from panoptes.robot.kinematics import POSE_DIM, CameraKinematics, rotation_to_6d


@dataclass(kw_only=True)
class ObservationInputs:
    """What the tokens are built from, after blink. Raw units (poses in metres, joints in radians)."""

    features: torch.Tensor  # (B, T_o, N, F)
    poses: torch.Tensor  # (B, T_o, N, 9)
    joints: torch.Tensor  # (B, T_o, J)
    camera_valid: torch.Tensor  # (B, T_o, N) bool; with blink "mask", dropped cameras are False
    dropped: torch.Tensor  # (B, T_o, N) bool: what blink dropped (all False outside training)


class WholeBodyPolicy(nn.Module):
    def __init__(
        self, cfg: ExperimentConfig, robot: RobotDescription, stats: NormalizerStats | dict | None = None
    ) -> None:
        super().__init__()
        self.cfg = cfg
        self.variant = get_variant(cfg.observation.variant)
        self.variant.check(robot)
        self.camera_names: list[str] = list(self.variant.cameras_for(robot))
        self.n_cameras = len(self.camera_names)
        self.n_joints = robot.n_joints
        p = cfg.policy
        self.T_o, self.T_p, self.T_a = p.T_o, p.T_p, p.T_a
        self.description_id = robot.description_id

        self.encoder: VisionEncoder = build_encoder(cfg.encoder, center_crop=cfg.observation.center_crop)
        self.kinematics: CameraKinematics | None = None
        if self.variant.pose_source is PoseSource.FK:
            self.kinematics = CameraKinematics(robot, self.camera_names)
        else:
            self.register_buffer("static_poses", static_camera_poses(robot, self.camera_names), persistent=False)
        self.normalizer = MinMaxNormalizer({JOINTS: self.n_joints, ACTION: self.n_joints, POSE: POSE_DIM})
        self.tokens = ObservationTokens(
            feature_dim=self.encoder.spec.feature_dim,
            n_joints=self.n_joints,
            T_o=self.T_o,
            d_model=p.d_model,
            pose_encoding=build_pose_encoding(cfg.pose.name, p.d_model - p.image_dim),
        )
        self.step_token = DiffusionStepToken(p.d_model)
        self.transformer = DiffusionTransformer(
            action_dim=self.n_joints,
            horizon=self.T_p,
            d_model=p.d_model,
            n_heads=p.n_heads,
            n_layers=p.n_layers,
            d_ff=p.d_ff,
            dropout=p.dropout,
        )
        for module in (self.tokens, self.step_token, self.transformer):  # never the (pretrained) encoder
            module.apply(init_weights)
        for embedding in (
            self.tokens.camera_step_embedding,
            self.tokens.joint_step_embedding,
            self.transformer.action_position,
        ):
            nn.init.normal_(embedding, std=0.02)
        self.noise_scheduler = build_noise_scheduler(cfg.diffusion)
        if stats is not None:
            self.set_stats(stats)

    # ---- facts --------------------------------------------------------------------------------------
    @property
    def n_cond_tokens(self) -> int:
        """Memory length: diffusion step + T_o joint tokens + T_o * N camera tokens (45 for the paper)."""
        return 1 + self.T_o + self.T_o * self.n_cameras

    @property
    def device(self) -> torch.device:
        return self.transformer.head.weight.device

    def parameter_counts(self) -> tuple[int, int]:
        """(trainable, frozen) parameter counts."""
        trainable = sum(p.numel() for p in self.parameters() if p.requires_grad)
        frozen = sum(p.numel() for p in self.parameters() if not p.requires_grad)
        return trainable, frozen

    def set_stats(self, stats: NormalizerStats | dict) -> None:
        """Min-max statistics for joints, actions and poses (a ``NormalizerStats``, or its plain dict);
        stored in the state_dict."""
        self.normalizer.set_stats(NormalizerStats.coerce(stats).ranges())

    # ---- observations -> memory ---------------------------------------------------------------------
    def image_features(self, images: torch.Tensor, train: bool = False) -> torch.Tensor:
        """uint8 (..., H, W, 3) -> (..., F): every camera of every step in ONE batched encoder call.
        Colour jitter (per image) only when ``train`` and jitter is enabled; never at inference."""
        lead = images.shape[:-3]
        x = self.encoder.resize(images.reshape(-1, *images.shape[-3:]))  # (n, 3, S, S) in [0, 1]
        if train and self.cfg.jitter.enabled:
            x = colour_jitter(x, self.cfg.jitter)
        x = self.encoder.normalize(x)
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.encoder.frozen):
            features = self.encoder(x)  # (n, F)
        return features.reshape(*lead, -1)

    def camera_poses(self, joints: torch.Tensor) -> torch.Tensor:
        """raw joints (B, T_o, J) -> camera poses (B, T_o, N, 9) in the variant's camera order."""
        if self.kinematics is None:
            return self.static_poses.to(joints.dtype).expand(*joints.shape[:-1], -1, -1)
        return self.kinematics(joints)

    def observation_inputs(self, obs: PolicyObservation, *, train: bool) -> ObservationInputs:
        """Check the observation, compute poses and features, and apply blink when ``train``."""
        device = self.device
        joints = obs[JOINTS].to(device=device, dtype=torch.float32)
        B = joints.shape[0]
        shape = (B, self.T_o, self.n_cameras)
        if joints.shape != (B, self.T_o, self.n_joints):
            raise ValueError(f"obs['joints'] must be (B, T_o={self.T_o}, J={self.n_joints}), got {tuple(joints.shape)}")
        valid = obs.get(CAMERA_VALID)
        valid = torch.ones(shape, dtype=torch.bool, device=device) if valid is None else valid.to(device, torch.bool)
        if valid.shape != shape:
            raise ValueError(f"obs['camera_valid'] must be (B, T_o, N_cam) = {shape}, got {tuple(valid.shape)}")
        blink = self.cfg.blink
        dropped = blink_mask(shape, blink.p if train else 0.0, device=device)
        black = train and blink.mode is BlinkMode.BLACK and blink.p > 0

        if FEATURES in obs:
            features = obs[FEATURES].to(device=device, dtype=torch.float32)
            if features.shape != (*shape, self.encoder.spec.feature_dim):
                raise ValueError(
                    f"obs['features'] must be (B, T_o, N_cam, F) = {(*shape, self.encoder.spec.feature_dim)} "
                    f"for encoder {self.encoder.name!r}, got {tuple(features.shape)}"
                )
            if black:
                features = black_out_features(features, dropped, self.encoder.black_feature())
        elif IMAGES in obs:
            images = obs[IMAGES]
            if images.dtype != torch.uint8 or images.ndim != 6 or tuple(images.shape[:3]) != shape:
                raise ValueError(
                    f"obs['images'] must be uint8 (B, T_o, N_cam, H, W, 3) with (B, T_o, N_cam) = {shape}, "
                    f"got {images.dtype} {tuple(images.shape)}"
                )
            if black:
                images = black_out_images(images, dropped.to(images.device))
            features = self.image_features(images, train=train)
        else:
            raise KeyError("observation needs 'images' (uint8 frames) or 'features' (from the feature cache)")

        if blink.mode is BlinkMode.MASK:
            valid = valid & ~dropped
        return ObservationInputs(
            features=features, poses=self.camera_poses(joints), joints=joints, camera_valid=valid, dropped=dropped
        )

    def condition(self, inputs: ObservationInputs) -> tuple[torch.Tensor, torch.Tensor]:
        """-> observation memory (B, T_o + T_o * N, d) and its key-padding mask (True = ignore)."""
        return self.tokens(
            inputs.features,
            self.normalizer.normalize(POSE, inputs.poses),
            self.normalizer.normalize(JOINTS, inputs.joints),
            inputs.camera_valid,
        )

    def denoise(
        self, sample: torch.Tensor, steps: torch.Tensor, memory: torch.Tensor, mask: torch.Tensor
    ) -> torch.Tensor:
        """One network evaluation: noisy actions (B, T_p, J) at diffusion steps (B,) -> prediction (B, T_p, J)."""
        full_memory = torch.cat([self.step_token(steps), memory], dim=1)  # (B, n_cond_tokens, d)
        full_mask = torch.cat([mask.new_zeros(mask.shape[0], 1), mask], dim=1)
        return self.transformer(sample, full_memory, full_mask)

    # ---- training and inference ---------------------------------------------------------------------
    def compute_loss(self, batch: Batch) -> LossOutput:
        """Diffusion loss on a batch; blink and jitter apply when ``self.training``."""
        action = batch[ACTION].to(self.device, torch.float32)
        if action.shape[1:] != (self.T_p, self.n_joints):
            raise ValueError(
                f"batch['action'] must be (B, T_p={self.T_p}, J={self.n_joints}), got {tuple(action.shape)}"
            )
        action = self.normalizer.normalize(ACTION, action)
        inputs = self.observation_inputs(batch, train=self.training)
        memory, mask = self.condition(inputs)
        B = action.shape[0]
        diffusion = self.cfg.diffusion
        noise = torch.randn_like(action)
        steps = torch.randint(0, diffusion.train_steps, (B,), device=action.device)
        # Input perturbation (Ning et al. 2023, as in the release): noise the input with a perturbed
        # noise, but regress the unperturbed one.
        input_noise = noise + diffusion.input_perturbation * torch.randn_like(noise)
        noisy = self.noise_scheduler.add_noise(action, input_noise, steps)
        prediction = self.denoise(noisy, steps, memory, mask)
        match diffusion.prediction_type:
            case PredictionType.EPSILON:
                target = noise
            case PredictionType.SAMPLE:
                target = action
            case PredictionType.V_PREDICTION:
                target = self.noise_scheduler.get_velocity(action, noise, steps)
        loss = F.mse_loss(prediction, target)
        return {LOSS: loss, BLINK_RATE: inputs.dropped.float().mean().detach()}

    @torch.no_grad()
    def predict_action(
        self,
        obs: PolicyObservation,
        num_inference_steps: int | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """-> (B, T_p, J) joint targets in model radians. No blink, no jitter, and no dropout: it runs in
        eval mode whatever mode the module is in, and puts every submodule's mode back afterwards.
        ``obs`` may carry precomputed ``features`` (B, T_o, N, F) instead of ``images`` (see ``image_features``)."""
        n_steps = self.inference_steps(num_inference_steps)  # checked before any encoding
        with self.evaluating():
            memory, mask = self.observation_memory(obs)
            return self.sample_actions(memory, mask, num_inference_steps=n_steps, generator=generator)

    @contextmanager
    def evaluating(self) -> Iterator[None]:
        """Eval mode inside, each submodule's own mode restored on leaving (inference on a module left in
        training mode otherwise samples with dropout active)."""
        modes = [(m, m.training) for m in self.modules()]
        self.eval()
        try:
            yield
        finally:
            for module, mode in modes:
                module.training = mode

    def inference_steps(self, num_inference_steps: int | None = None) -> int:
        """The DDIM/DDPM step count to sample with: the config's unless given; must be in [1, train_steps]."""
        n_steps = self.cfg.diffusion.inference_steps if num_inference_steps is None else num_inference_steps
        if not 1 <= n_steps <= self.cfg.diffusion.train_steps:
            raise ValueError(f"num_inference_steps must be in [1, {self.cfg.diffusion.train_steps}], got {n_steps}")
        return n_steps

    def observation_memory(self, obs: PolicyObservation) -> tuple[torch.Tensor, torch.Tensor]:
        """Inference memory (B, T_o + T_o * N, d) and key-padding mask from an observation (no blink,
        no jitter, eval mode); what ``sample_actions`` conditions on. ``obs`` may carry ``features`` or ``images``."""
        with self.evaluating():
            return self.condition(self.observation_inputs(obs, train=False))

    @torch.no_grad()
    def sample_actions(
        self,
        memory: torch.Tensor,
        mask: torch.Tensor,
        num_inference_steps: int | None = None,
        generator: torch.Generator | None = None,
        denoise: Callable[[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """The denoising loop: memory (B, L, d) and mask (B, L) -> (B, T_p, J) model radians.

        ``denoise`` replaces ``self.denoise`` for each network evaluation (same signature; an inference
        engine passes a compiled, autocast or CUDA-graph version); its output is used as float32. Eval mode
        (no dropout) while it runs."""
        with self.evaluating():
            return self._sample_actions(memory, mask, num_inference_steps, generator, denoise)

    def _sample_actions(self, memory, mask, num_inference_steps, generator, denoise) -> torch.Tensor:
        denoise = self.denoise if denoise is None else denoise
        shape = (memory.shape[0], self.T_p, self.n_joints)
        sample = denoise_from_noise(
            self.noise_scheduler, self.inference_steps(num_inference_steps), shape, denoise, memory, mask, generator
        )
        return self.normalizer.unnormalize(ACTION, sample)

    def forward(self, obs: PolicyObservation) -> torch.Tensor:
        return self.predict_action(obs)


def static_camera_poses(robot: RobotDescription, cameras: list[str]) -> torch.Tensor:
    """(N, 9) poses of cameras fixed in the world (base frame), from the description."""
    poses = []
    for name in cameras:
        cam = robot.camera(name)
        R = torch.as_tensor(cam.rotation_matrix, dtype=torch.float32)
        poses.append(torch.cat([torch.as_tensor(cam.position, dtype=torch.float32), rotation_to_6d(R)]))
    return torch.stack(poses)
