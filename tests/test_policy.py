"""The whole-body policy: loss, sampling, camera/pose pairing, masks, blink, jitter, normaliser, size."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from panoptes.config import JitterConfig, deep_merge, experiment_from_dict
from panoptes.policy.augment import adjust, colour_jitter
from panoptes.policy.blink import blink_mask
from panoptes.policy.model import WholeBodyPolicy
from panoptes.policy.normalizer import MinMaxNormalizer
from panoptes.robot import get_robot
from panoptes.robot.kinematics import CameraKinematics

ROBOT = get_robot("robopanoptes")
J = ROBOT.n_joints
TINY = {
    "name": "tiny",
    "encoder": {"name": "tiny-cnn", "weights": "random"},
    "policy": {"n_layers": 2, "d_model": 32, "n_heads": 2, "d_ff": 64, "image_dim": 16, "dropout": 0.0},
}
# Actions deliberately off-centre: an unnormalised sample must land in [0.5, 2.5], a normalised one would not.
STATS = {
    "joints": {"min": [-1.0] * J, "max": [1.0] * J},
    "action": {"min": [0.5] * J, "max": [2.5] * J},
    "pose": {"min": [-0.3, -0.3, 0.0, -1, -1, -1, -1, -1, -1], "max": [0.3, 0.3, 0.5, 1, 1, 1, 1, 1, 1]},
}


def make_policy(seed: int = 0, **delta) -> WholeBodyPolicy:
    torch.manual_seed(seed)
    return WholeBodyPolicy(experiment_from_dict(deep_merge(TINY, delta)), ROBOT, STATS)


def make_obs(policy: WholeBodyPolicy, B: int = 2, seed: int = 0, with_action: bool = False) -> dict:
    """Each camera sees its own flat colour (so cameras are distinguishable), joints differ per step."""
    g = torch.Generator().manual_seed(seed)
    N = policy.n_cameras
    colours = torch.randint(0, 256, (B, policy.T_o, N, 1, 1, 3), dtype=torch.uint8, generator=g)
    obs = {
        "images": colours.expand(B, policy.T_o, N, 24, 32, 3).clone(),
        "joints": 0.4 * torch.randn(B, policy.T_o, J, generator=g),
        "camera_valid": torch.ones(B, policy.T_o, N, dtype=torch.bool),
    }
    if with_action:
        obs["action"] = 0.5 + 2 * torch.rand(B, policy.T_p, J, generator=g)
    return obs


def sensitise(policy: WholeBodyPolicy) -> None:
    """Re-initialise the policy's matrices at unit gain: Diffusion Policy's N(0, 0.02) init makes the output
    of an untrained network so flat that effects of the observation sit near float rounding."""
    for module in (policy.tokens, policy.step_token, policy.transformer):
        for p in module.parameters():
            if p.ndim >= 2:
                torch.nn.init.normal_(p, std=p.shape[-1] ** -0.5)


# ---- training and sampling ---------------------------------------------------------------------------


def test_loss_is_finite_and_trains_the_policy_not_the_frozen_encoder():
    policy = make_policy().train()
    out = policy.compute_loss(make_obs(policy, with_action=True))
    assert out["loss"].ndim == 0 and torch.isfinite(out["loss"])
    out["loss"].backward()
    assert all(p.grad is not None for p in policy.transformer.parameters())
    assert policy.tokens.image_proj.weight.grad.abs().sum() > 0
    assert policy.tokens.pose_encoding.position.weight.grad.abs().sum() > 0
    assert all(p.grad is None for p in policy.encoder.parameters())


def test_a_trainable_encoder_learns_through_the_loss():
    policy = make_policy(encoder={"frozen": False}).train()
    policy.compute_loss(make_obs(policy, with_action=True))["loss"].backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.encoder.parameters())


def test_predict_action_is_unnormalised_deterministic_and_step_count_settable():
    policy = make_policy().eval()
    obs = make_obs(policy)
    a = policy.predict_action(obs, generator=torch.Generator().manual_seed(1))
    assert a.shape == (2, policy.T_p, J) and torch.isfinite(a).all()
    assert a.min() >= 0.5 - 1e-5 and a.max() <= 2.5 + 1e-5  # clip_sample keeps x0 in [-1, 1] -> stats range
    b = policy.predict_action(obs, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(a, b)
    c = policy.predict_action(obs, num_inference_steps=3, generator=torch.Generator().manual_seed(1))
    assert c.shape == a.shape and not torch.allclose(a, c)
    with pytest.raises(ValueError, match="num_inference_steps"):
        policy.predict_action(obs, num_inference_steps=51)


def test_precomputed_features_give_the_same_actions():
    policy = make_policy().eval()
    obs = make_obs(policy)
    features = policy.image_features(obs["images"])  # one batched call, as the feature cache makes them
    assert features.shape == (2, policy.T_o, policy.n_cameras, policy.encoder.spec.feature_dim)
    cached = {"features": features, "joints": obs["joints"], "camera_valid": obs["camera_valid"]}
    torch.testing.assert_close(
        policy.predict_action(obs, generator=torch.Generator().manual_seed(3)),
        policy.predict_action(cached, generator=torch.Generator().manual_seed(3)),
    )
    with pytest.raises(ValueError, match="features"):
        policy.predict_action({**cached, "features": features[..., :5]})


def test_ddpm_scheduler_samples_too():
    policy = make_policy(diffusion={"scheduler": "ddpm", "inference_steps": 4}).eval()
    a = policy.predict_action(make_obs(policy), generator=torch.Generator().manual_seed(0))
    assert type(policy.noise_scheduler).__name__ == "DDPMScheduler" and torch.isfinite(a).all()


def test_no_jitter_or_blink_at_inference_even_in_train_mode():
    policy = make_policy(blink={"p": 0.5}).train()  # dropout 0 in TINY: train mode adds nothing else
    obs = make_obs(policy)
    a = policy.predict_action(obs, generator=torch.Generator().manual_seed(0))
    b = policy.predict_action(obs, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(a, b)
    torch.testing.assert_close(policy.image_features(obs["images"]), policy.image_features(obs["images"]))
    assert not torch.allclose(policy.image_features(obs["images"], train=True), policy.image_features(obs["images"]))


# ---- tokens: which camera, which pose, which step ----------------------------------------------------


def test_memory_length_per_variant():
    assert make_policy().n_cond_tokens == 21 * 2 + 2 + 1 == 45
    head = make_policy(observation={"variant": "head"})
    assert head.camera_names == ["head_tip"] and head.n_cond_tokens == 5
    memory, mask = head.condition(head.observation_inputs(make_obs(head), train=False))
    assert memory.shape == (2, head.n_cond_tokens - 1, 32) and mask.shape == (2, head.n_cond_tokens - 1)


def test_token_k_carries_camera_k_pose_at_step_t():
    """The release paired image k with another camera's pose; here every token pairs with its own."""
    policy = make_policy().eval()
    obs = make_obs(policy)
    inputs = policy.observation_inputs(obs, train=False)
    tokens = policy.tokens.camera_tokens(inputs.features, policy.normalizer.normalize("pose", inputs.poses))
    image_dim = policy.tokens.image_proj.out_features
    for k in (0, 5, 13, 20):
        name = policy.camera_names[k]
        own = CameraKinematics(ROBOT, [name])(obs["joints"])[:, :, 0]  # (B, T_o, 9): camera k, each step
        torch.testing.assert_close(inputs.poses[:, :, k], own)
        expected = policy.tokens.pose_encoding(policy.normalizer.normalize("pose", own))
        step = policy.tokens.camera_step_embedding[None, :, image_dim:]
        torch.testing.assert_close(tokens[:, :, k, image_dim:], expected + step)
        features_k = policy.encoder.encode(obs["images"][:, :, k].flatten(0, 1)).view(2, policy.T_o, -1)
        torch.testing.assert_close(inputs.features[:, :, k], features_k)
    assert not torch.allclose(inputs.poses[:, 0], inputs.poses[:, 1])  # the steps' own joints, not one pose


def _swap(x: torch.Tensor, a: int, b: int) -> torch.Tensor:
    perm = list(range(x.shape[2]))
    perm[a], perm[b] = b, a
    return x[:, :, perm]


def test_swapping_two_cameras_permutes_tokens_and_keeps_the_action():
    policy = make_policy().eval()
    sensitise(policy)
    inputs = policy.observation_inputs(make_obs(policy), train=False)
    a, b = 0, 7  # head tip and a link-4 side camera: very different poses and images
    swapped = replace(inputs, features=_swap(inputs.features, a, b), poses=_swap(inputs.poses, a, b))
    poses_only = replace(inputs, poses=_swap(inputs.poses, a, b))

    def tokens(i):
        return policy.tokens.camera_tokens(i.features, policy.normalizer.normalize("pose", i.poses))

    torch.testing.assert_close(tokens(swapped), _swap(tokens(inputs), a, b))

    sample = torch.randn(2, policy.T_p, J, generator=torch.Generator().manual_seed(0))
    steps = torch.tensor([5, 40])

    def denoise(i):
        with torch.no_grad():
            return policy.denoise(sample, steps, *policy.condition(i))

    reference = denoise(inputs)
    permutation_error = (denoise(swapped) - reference).abs().max()
    pose_effect = (denoise(poses_only) - reference).abs().max()
    assert permutation_error < 1e-5, "no per-camera index embedding: the camera set is what matters"
    assert pose_effect > 1e-3 and pose_effect > 100 * permutation_error, "which pose goes with which image matters"


def test_invalid_cameras_are_ignored():
    policy = make_policy().eval()
    sensitise(policy)
    obs = make_obs(policy)
    obs["camera_valid"][:, 1, 3] = False  # camera 3 failed at the latest step
    sample, steps = torch.randn(2, policy.T_p, J), torch.tensor([10, 10])

    def denoise(o):
        with torch.no_grad():
            return policy.denoise(sample, steps, *policy.condition(policy.observation_inputs(o, train=False)))

    reference = denoise(obs)
    changed = {**obs, "images": obs["images"].clone()}
    changed["images"][:, 1, 3] = 255 - changed["images"][:, 1, 3]
    torch.testing.assert_close(denoise(changed), reference)
    features = policy.image_features(obs["images"])
    features[:, 1, 3] = float("nan")  # whatever a dead camera produces
    nan_obs = {"features": features, "joints": obs["joints"], "camera_valid": obs["camera_valid"]}
    torch.testing.assert_close(denoise(nan_obs), reference)
    visible = {**changed, "camera_valid": torch.ones_like(obs["camera_valid"])}
    assert not torch.allclose(denoise(visible), reference)


def test_static_cameras_take_the_descriptions_pose():
    policy = make_policy(observation={"variant": "top-down"})
    assert policy.kinematics is None and policy.camera_names == ["top_down"]
    poses = policy.camera_poses(torch.randn(3, policy.T_o, J))
    assert poses.shape == (3, policy.T_o, 1, 9)
    torch.testing.assert_close(poses[..., :3], torch.tensor([0.0, 0.0, 1.10]).expand(3, policy.T_o, 1, 3))
    assert torch.allclose(poses[0], poses[2])  # the joints do not move it


# ---- blink ---------------------------------------------------------------------------------------------


def test_blink_rate_is_p_independently_per_step():
    p = 0.05
    dropped = blink_mask((4000, 2, 21), p, generator=torch.Generator().manual_seed(0))
    n = dropped.numel()
    assert abs(dropped.float().mean().item() - p) < 4 * (p * (1 - p) / n) ** 0.5
    both = (dropped[:, 0] & dropped[:, 1]).float().mean().item()
    assert abs(both - p * p) < 0.002, "steps are dropped independently, not a whole observation window"
    assert not blink_mask((3, 2, 4), 0.0).any()


def test_blink_mask_mode_masks_dropped_cameras_only_when_training():
    policy = make_policy(blink={"p": 0.3, "mode": "mask"})
    obs = make_obs(policy, B=8)
    policy.train()
    inputs = policy.observation_inputs(obs, train=True)
    assert inputs.dropped.any()
    assert torch.equal(inputs.camera_valid, ~inputs.dropped)
    _, mask = policy.condition(inputs)
    assert torch.equal(mask[:, policy.T_o :], inputs.dropped.flatten(1))  # the key-padding mask, cameras part
    assert not mask[:, : policy.T_o].any()  # joint tokens are never dropped
    assert policy.compute_loss({**obs, "action": 1.5 + torch.zeros(8, policy.T_p, J)})["blink_rate"] > 0
    policy.eval()
    assert not policy.observation_inputs(obs, train=False).dropped.any()
    assert policy.compute_loss({**obs, "action": 1.5 + torch.zeros(8, policy.T_p, J)})["blink_rate"] == 0


@pytest.mark.parametrize("source", ["images", "features"])
def test_blink_black_mode_shows_a_black_frame_and_keeps_the_pose(source):
    policy = make_policy(blink={"p": 0.3, "mode": "black"}).train()
    obs = make_obs(policy, B=8)
    if source == "features":
        obs = {**obs, "features": policy.image_features(obs.pop("images"))}
    inputs = policy.observation_inputs(obs, train=True)
    dropped = inputs.dropped
    assert dropped.any() and inputs.camera_valid.all()  # not masked: the token stays, with its pose
    black = policy.encoder.black_feature().detach()
    torch.testing.assert_close(inputs.features[dropped], black.expand(int(dropped.sum()), -1))
    assert not torch.allclose(inputs.features[~dropped], black.expand(int((~dropped).sum()), -1))


# ---- colour jitter -----------------------------------------------------------------------------------


def test_jitter_factors_are_drawn_per_image():
    x = torch.rand(1, 3, 8, 8).expand(6, -1, -1, -1)  # six copies of one image
    y = colour_jitter(x, JitterConfig(), generator=torch.Generator().manual_seed(0))
    assert y.shape == x.shape and 0 <= y.min() and y.max() <= 1
    differences = [(y[i] - y[0]).abs().max() for i in range(1, 6)]
    assert min(differences) > 1e-3, "every image gets its own factors"
    off = JitterConfig(brightness=0, contrast=0, saturation=0, hue=0)
    torch.testing.assert_close(colour_jitter(x, off), x)


def test_jitter_adjustments_match_torchvision():
    import torchvision.transforms.v2.functional as TF

    x = torch.rand(3, 3, 10, 10, generator=torch.Generator().manual_seed(0))
    neutral = {
        "brightness": torch.ones(3),
        "contrast": torch.ones(3),
        "saturation": torch.ones(3),
        "hue": torch.zeros(3),
    }
    for name, value in [("brightness", 1.3), ("contrast", 0.6), ("saturation", 1.5), ("hue", 0.08), ("hue", -0.05)]:
        ours = adjust(x, **{**neutral, name: torch.full((3,), value)})
        theirs = getattr(TF, f"adjust_{name}")(x, value)
        torch.testing.assert_close(ours, theirs, atol=1e-5, rtol=0), name


# ---- normaliser ----------------------------------------------------------------------------------------


def test_normaliser_round_trips_handles_constant_dims_and_is_saved():
    norm = MinMaxNormalizer({"x": 3})
    with pytest.raises(RuntimeError, match="set_stats"):
        norm.normalize("x", torch.zeros(3))
    norm.set_stats({"x": {"min": [0.0, -2.0, 1.0], "max": [4.0, 2.0, 1.0]}})  # last dim constant
    x = torch.tensor([[0.0, -2.0, 1.0], [4.0, 2.0, 1.0], [2.0, 0.0, 1.0]])
    n = norm.normalize("x", x)
    torch.testing.assert_close(n, torch.tensor([[-1.0, -1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 0.0]]))
    torch.testing.assert_close(norm.unnormalize("x", n), x)
    other = MinMaxNormalizer({"x": 3})
    other.load_state_dict(norm.state_dict())  # what a checkpoint restores
    torch.testing.assert_close(other.normalize("x", x), n)
    with pytest.raises(ValueError, match="min <= max"):
        norm.set_stats({"x": {"min": [1.0, 0.0, 0.0], "max": [0.0, 1.0, 1.0]}})
    with pytest.raises(ValueError, match="3 values"):
        norm.set_stats({"x": {"min": [0.0], "max": [1.0]}})


def test_policy_state_dict_carries_the_statistics():
    policy = make_policy()
    fresh = WholeBodyPolicy(policy.cfg, ROBOT)  # no stats
    fresh.load_state_dict(policy.state_dict())
    obs = make_obs(policy)
    torch.testing.assert_close(
        fresh.eval().predict_action(obs, generator=torch.Generator().manual_seed(0)),
        policy.eval().predict_action(obs, generator=torch.Generator().manual_seed(0)),
    )


# ---- size ----------------------------------------------------------------------------------------------


def test_paper_configuration_parameter_count():
    """7 pre-norm decoder layers at width 768 plus the token projections; the CLIP tower is frozen."""
    cfg = experiment_from_dict({"name": "paper", "encoder": {"name": "clip-vit-b16", "weights": "random"}})
    policy = WholeBodyPolicy(cfg, ROBOT)
    d, ff, L, F, img, T_o, T_p = 768, 3072, 7, 768, 384, 2, 16
    per_layer = 2 * (4 * d * d + 4 * d) + (2 * d * ff + d + ff) + 3 * 2 * d  # self-, cross-attn, FFN, 3 norms
    tokens = (F * img + img) + (3 * 192 + 192) + (6 * 192 + 192) + (J * d + d) + 2 * T_o * d
    step = 2 * (d * d + d)  # sinusoidal -> MLP
    transformer = (J * d + d) + T_p * d + L * per_layer + 2 * d + (d * J + J)  # action in, positions, out
    trainable, frozen = policy.parameter_counts()
    assert sum(p.numel() for p in policy.transformer.decoder.parameters()) == L * per_layer
    assert trainable == tokens + step + transformer
    assert frozen == sum(p.numel() for p in policy.encoder.parameters()) > 85_000_000
    assert policy.n_cond_tokens == 45


def test_predict_action_runs_in_eval_mode_and_restores_each_modules_mode():
    policy = make_policy(policy={"dropout": 0.5})
    obs = make_obs(policy)
    reference = policy.eval().predict_action(obs, generator=torch.Generator().manual_seed(0))
    policy.train()
    policy.tokens.eval()  # a mixed state must come back as it was
    modes = {name: m.training for name, m in policy.named_modules()}
    action = policy.predict_action(obs, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(action, reference)  # with dropout active the actions move (by ~0.8 rad)
    memory, mask = policy.observation_memory(obs)
    sampled = policy.sample_actions(memory, mask, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(sampled, reference)
    assert {name: m.training for name, m in policy.named_modules()} == modes
