"""The release's forward pass re-derived from docs/formats.md §2.4-2.6 on its raw state dict, independently
of ``panoptes.policy.release``: images stacked per ``camera{i}_rgb`` key in sorted-key order with time
inside, poses flattened time-major, the time token appended last, ``cond_pos_emb`` on all 45, torch's
decoder, diffusers' DDIM. Inputs are what the release's policy took: BGR float images in [0, 1], servo
joints, stored (interleaved) camera poses.

The image model is built the way the release's ``TransformerObsEncoder`` builds it, from the model name
in its cfg: ``timm.create_model(model_name, pretrained=False, global_pool='', num_classes=0)``. timm's
definition of that name (not panoptes, not this file) fixes its heads, pre-norm, activation and LayerNorm
eps, so a panoptes encoder that chose any of them differently is seen here."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

IMAGENET_MEAN = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
IMAGENET_STD = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)


def _sub(sd: dict, prefix: str) -> dict:
    return {k[len(prefix) :]: v for k, v in sd.items() if k.startswith(prefix)}


class ReleaseReference:
    def __init__(self, sd: dict, *, model_name: str, n_heads: int) -> None:
        import timm

        self.sd = sd
        self.vit = timm.create_model(model_name=model_name, pretrained=False, global_pool="", num_classes=0).eval()
        self.vit.load_state_dict(_sub(sd, "obs_encoder.key_model_map.camera0_rgb."), strict=True)
        n_emb = sd["model.pos_emb"].shape[-1]
        n_layers = len({k.split(".")[3] for k in sd if k.startswith("model.decoder.layers.")})
        layer = nn.TransformerDecoderLayer(
            n_emb, n_heads, 4 * n_emb, dropout=0.1, activation="gelu", batch_first=True, norm_first=True
        )
        self.decoder = nn.TransformerDecoder(layer, n_layers).eval()
        self.decoder.load_state_dict(_sub(sd, "model.decoder."), strict=True)

    def norm(self, key: str, x: torch.Tensor) -> torch.Tensor:
        p = f"normalizer.params_dict.{key}."
        return x * self.sd[p + "scale"] + self.sd[p + "offset"]

    def lin(self, prefix: str, x: torch.Tensor) -> torch.Tensor:
        return F.linear(x, self.sd[prefix + ".weight"], self.sd[prefix + ".bias"])

    @torch.no_grad()
    def condition(self, obs: dict) -> torch.Tensor:
        """obs: camera{i}_rgb (B, T, 3, H, W) BGR [0, 1]; joint_pos (B, T, J); camera_pos (B, T, N, 3);
        camera_ori (B, T, N, 6) -> cond (B, 45, n_emb) before the time token is appended."""
        keys = sorted(k for k in obs if k.endswith("_rgb"))
        B, T = obs["joint_pos"].shape[:2]
        stacked = torch.cat([obs[k].reshape(B * T, *obs[k].shape[2:]) for k in keys])  # (K*B*T, 3, H, W)
        x = (stacked - IMAGENET_MEAN) / IMAGENET_STD
        feat = self.vit(x)[:, 0]  # class token after the final norm
        img = self.lin("obs_encoder.key_projection_map.camera0_rgb", feat)
        img = img.reshape(len(keys), B, T, -1).permute(1, 0, 2, 3).reshape(B, len(keys) * T, -1)
        pos = self.norm("camera_pos", obs["camera_pos"].reshape(B, T, -1)).reshape(B, T, -1, 3)
        ori = self.norm("camera_ori", obs["camera_ori"].reshape(B, T, -1)).reshape(B, T, -1, 6)
        pos = self.lin("obs_encoder.key_projection_map.camera_pos", pos).reshape(B, -1, img.shape[-1] // 2)
        ori = self.lin("obs_encoder.key_projection_map.camera_ori", ori).reshape(B, -1, img.shape[-1] // 2)
        joints = self.lin("obs_encoder.key_projection_map.joint_pos", self.norm("joint_pos", obs["joint_pos"]))
        return torch.cat([torch.cat([img, pos, ori], dim=-1), joints], dim=1)  # (B, 44, n_emb)

    @torch.no_grad()
    def eps(self, sample: torch.Tensor, t: torch.Tensor, obs_tokens: torch.Tensor) -> torch.Tensor:
        n = obs_tokens.shape[-1]
        half = n // 2
        f = torch.exp(torch.arange(half) * -(math.log(10000) / (half - 1)))
        arg = t.expand(sample.shape[0]).float()[:, None] * f[None]
        time = torch.cat([arg.sin(), arg.cos()], dim=-1)[:, None]  # (B, 1, n)
        cond = torch.cat([obs_tokens, time], dim=1) + self.sd["model.cond_pos_emb"]
        x = self.lin("model.input_emb", sample) + self.sd["model.pos_emb"]
        x = self.decoder(x, cond)
        x = F.layer_norm(x, (n,), self.sd["model.ln_f.weight"], self.sd["model.ln_f.bias"])
        return self.lin("model.head", x)

    @torch.no_grad()
    def predict_action(self, obs: dict, noise: torch.Tensor, steps: int = 16) -> torch.Tensor:
        from diffusers import DDIMScheduler

        sched = DDIMScheduler(
            num_train_timesteps=50, beta_schedule="squaredcos_cap_v2", clip_sample=True,
            set_alpha_to_one=True, steps_offset=0, prediction_type="epsilon",
        )  # fmt: skip
        sched.set_timesteps(steps)
        tokens = self.condition(obs)
        x = noise.clone()
        for t in sched.timesteps:
            x = sched.step(self.eps(x, t, tokens), t, x).prev_sample
        p = "normalizer.params_dict.action."
        return (x - self.sd[p + "offset"]) / self.sd[p + "scale"]  # servo radians
