"""The inference engine: the rolling feature cache gives exactly the naive path's actions, while
encoding only the newest step; one batch per call; DDIM steps settable; the runner accepts it."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import pytest
import torch

from panoptes.config import deep_merge, experiment_from_dict
from panoptes.cpu import has_amx_bf16
from panoptes.policy.inference import InferenceConfig, InferenceEngine, use_bf16
from panoptes.policy.model import WholeBodyPolicy
from panoptes.robot import get_robot
from panoptes.runtime.runner import ChunkPolicy, predict_chunk

ROBOT = get_robot("robopanoptes")
J = ROBOT.n_joints
TINY = {
    "name": "tiny",
    "encoder": {"name": "tiny-cnn", "weights": "random"},
    "observation": {"variant": "neck"},
    "policy": {"n_layers": 2, "d_model": 32, "n_heads": 2, "d_ff": 64, "image_dim": 16, "dropout": 0.0},
    "diffusion": {"inference_steps": 4},
    "jitter": {"enabled": True},  # training-only: must not run at inference
}
STATS = {
    "joints": {"min": [-1.0] * J, "max": [1.0] * J},
    "action": {"min": [-1.0] * J, "max": [1.0] * J},
    "pose": {"min": [-0.3, -0.3, 0.0, -1, -1, -1, -1, -1, -1], "max": [0.3, 0.3, 0.5, 1, 1, 1, 1, 1, 1]},
}


def make_policy(**delta) -> WholeBodyPolicy:
    torch.manual_seed(0)
    policy = WholeBodyPolicy(experiment_from_dict(deep_merge(TINY, delta)), ROBOT, STATS).eval()
    for module in (policy.tokens, policy.step_token, policy.transformer):  # unit gain: actions depend on images
        for p in module.parameters():
            if p.ndim >= 2:
                torch.nn.init.normal_(p, std=p.shape[-1] ** -0.5)
    return policy


def stream(policy: WholeBodyPolicy, n: int, seed: int = 0) -> list[dict[str, np.ndarray]]:
    """The observations a runner sees over ``n`` observation ticks: a window of T_o steps sliding one
    step at a time (the first window padded by repeating its step, as the assembler does)."""
    rng = np.random.default_rng(seed)
    N = policy.n_cameras
    steps = [
        (rng.integers(0, 256, (N, 24, 32, 3), dtype=np.uint8), rng.normal(0, 0.3, J).astype(np.float32))
        for _ in range(n)
    ]
    out = []
    for i in range(n):
        window = [steps[max(0, j)] for j in range(i - policy.T_o + 1, i + 1)]
        out.append(
            {
                "images": np.stack([w[0] for w in window])[None],
                "camera_valid": np.ones((1, policy.T_o, N), bool),
                "joints": np.stack([w[1] for w in window])[None],
            }
        )
    return out


def naive(policy: WholeBodyPolicy, obs: dict, seed: int, steps: int | None = None) -> torch.Tensor:
    tensors = {k: torch.from_numpy(v) for k, v in obs.items()}
    return policy.predict_action(tensors, num_inference_steps=steps, generator=torch.Generator().manual_seed(seed))


@contextmanager
def count_encoder_images(policy: WholeBodyPolicy) -> Iterator[list[int]]:
    """The batch size of every encoder call inside the block."""
    batches: list[int] = []
    handle = policy.encoder.register_forward_hook(lambda m, args, out: batches.append(args[0].shape[0]))
    try:
        yield batches
    finally:
        handle.remove()


@pytest.fixture(scope="module")
def policy() -> WholeBodyPolicy:
    return make_policy()


def test_cached_engine_equals_naive_path_and_encodes_only_the_newest_step(policy):
    engine = InferenceEngine(policy, InferenceConfig(exact=True))
    obs_stream = stream(policy, 5)
    expected = [naive(policy, obs, seed=i) for i, obs in enumerate(obs_stream)]
    with count_encoder_images(policy) as batches:
        for i, obs in enumerate(obs_stream):
            got = engine.predict_action(obs, generator=torch.Generator().manual_seed(i))
            assert torch.equal(got, expected[i]), f"call {i}: max diff {(got - expected[i]).abs().max()}"
    N = policy.n_cameras
    # First call: both steps are the same padded step, encoded once. Later: only the newest step.
    assert batches == [N] * 5
    assert engine.stats.steps_encoded == 5 and engine.stats.steps_reused == 5
    # Different generators give different samples, so the equality above is not vacuous.
    assert not torch.equal(expected[0], naive(policy, obs_stream[0], seed=99))


def test_a_changed_frame_is_never_taken_from_the_cache(policy):
    engine = InferenceEngine(policy, InferenceConfig(exact=True))
    first, second = stream(policy, 2)
    engine.predict_action(first, generator=torch.Generator().manual_seed(0))
    tampered = {k: v.copy() for k, v in second.items()}
    tampered["images"][0, 0, 1, 3, 4, 0] ^= 1  # one bit of one pixel of the older step's camera 1
    got = engine.predict_action(tampered, generator=torch.Generator().manual_seed(1))
    assert engine.stats.steps_reused == 1  # only the first call's padding: nothing matched the tampered step
    assert torch.equal(got, naive(policy, tampered, seed=1))


def test_all_missing_steps_are_one_encoder_batch_and_cache_can_be_off(policy):
    engine = InferenceEngine(policy, InferenceConfig(exact=True, feature_cache=False))
    obs = stream(policy, 3)[2]  # two distinct steps
    with count_encoder_images(policy) as batches:
        got = engine.predict_action(obs, generator=torch.Generator().manual_seed(4))
        engine.predict_action(obs, generator=torch.Generator().manual_seed(4))
    assert batches == [policy.T_o * policy.n_cameras] * 2  # no cache: every call re-encodes both, in one batch
    assert torch.equal(got, naive(policy, obs, seed=4))


def test_ddim_steps_are_settable_and_prefetch_fills_the_cache(policy):
    engine = InferenceEngine(policy, InferenceConfig(exact=True, num_inference_steps=2))
    obs = stream(policy, 3)
    assert engine.num_inference_steps == 2
    a = engine.predict_action(obs[1], generator=torch.Generator().manual_seed(0))
    assert torch.equal(a, naive(policy, obs[1], seed=0, steps=2))
    b = engine.predict_action(obs[1], num_inference_steps=3, generator=torch.Generator().manual_seed(0))
    assert torch.equal(b, naive(policy, obs[1], seed=0, steps=3)) and not torch.equal(a, b)
    with count_encoder_images(policy) as batches:
        engine.prefetch(obs[2])  # its older step is cached already: encodes the newest only
        engine.predict_action(obs[2])
    assert batches == [policy.n_cameras]
    with pytest.raises(ValueError, match="num_inference_steps"):
        InferenceEngine(policy, InferenceConfig(num_inference_steps=51))
    assert InferenceConfig(compile="encoder,denoiser").compile == ("encoder", "denoiser")
    with pytest.raises(ValueError, match="compile parts"):
        InferenceConfig(compile="decoder")
    with pytest.raises(ValueError, match="exact"):
        InferenceConfig(exact=True, precision="bf16")


def test_engine_is_a_chunk_policy_for_the_runner(policy):
    engine = InferenceEngine(policy, InferenceConfig(exact=True))
    assert isinstance(engine, ChunkPolicy)
    assert (engine.camera_names, engine.T_o, engine.T_p, engine.T_a) == (
        policy.camera_names,
        policy.T_o,
        policy.T_p,
        policy.T_a,
    )
    chunk = predict_chunk(engine, stream(policy, 1)[0])  # the runner's own call, under inference_mode
    assert chunk.shape == (policy.T_p, J) and np.isfinite(chunk).all()


def test_fast_path_stays_within_rounding_and_bf16_only_where_it_helps(policy):
    assert use_bf16("fp32", torch.device("cpu")) is False
    assert use_bf16("bf16", torch.device("cpu"), width=32) is True
    assert use_bf16("auto", torch.device("cuda"), width=32) is True
    if has_amx_bf16():
        assert use_bf16("auto", torch.device("cpu")) is True  # the encoder
        assert use_bf16("auto", torch.device("cpu"), width=256) is False  # a narrow decoder is faster in fp32
    obs = stream(policy, 2)[1]
    ref = naive(policy, obs, seed=0)
    fast = InferenceEngine(policy, InferenceConfig(precision="fp32"))  # cached-KV denoiser, channels-last encoder
    assert fast.cached_kv and fast.channels_last and not fast.encoder_bf16
    got = fast.predict_action(obs, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(got, ref, rtol=0, atol=1e-5)
    bf16 = InferenceEngine(policy, InferenceConfig(precision="bf16"))
    got = bf16.predict_action(obs, generator=torch.Generator().manual_seed(0))
    assert got.dtype == torch.float32 and torch.isfinite(got).all()
    assert (got - ref).abs().max() < 0.1  # bf16 rounding, radians; the bench reports the paper model's figure


class _Stepper:
    """A clock, frame source and joint source whose frames change at every observation tick."""

    def __init__(self, policy: WholeBodyPolicy, clock=None) -> None:
        from panoptes.interfaces import Frame, JointState

        self._frame, self._state = Frame, JointState
        self.t = 0.0
        self.clock = clock or self
        self.camera_names = list(policy.camera_names)

    def now(self) -> float:
        return self.t

    def sleep_until(self, t: float) -> None:
        self.t = max(self.t, t)

    def latest_frames(self):
        t = self.clock.now()
        seq = int(t * 10)  # a new frame every 0.1 s
        img = np.random.default_rng(seq).integers(0, 256, (24, 32, 3), dtype=np.uint8)
        return [self._frame(camera=c, timestamp=t, image=img, seq=seq) for c in self.camera_names]

    def read_joints(self):
        return self._state(timestamp=self.clock.now(), position=np.zeros(J))

    def command_joints(self, target) -> None:
        pass


def _run(policy: WholeBodyPolicy, clock, duration: float, asynchronous: bool):
    from panoptes.runtime.observer import ObservationAssembler
    from panoptes.runtime.runner import ChunkRunner, RunnerConfig

    engine = InferenceEngine(policy, InferenceConfig(exact=True))
    robot = _Stepper(policy, clock)
    clock = robot.clock
    assembler = ObservationAssembler(robot, robot, policy.camera_names, policy.T_o, clock)
    config = RunnerConfig(asynchronous=asynchronous, max_velocity=100)
    runner = ChunkRunner(engine, assembler, robot, clock, ROBOT.joint_limits, config)
    return engine, runner.run(duration)


def test_runner_prefetches_so_each_chunk_call_encodes_only_the_newest_step(policy):
    engine, stats = _run(policy, None, 3.2, asynchronous=False)
    assert stats.chunks == 4 and stats.prefetches == 3  # T_a = 8 steps a chunk; each later one prefetched
    # the first call encodes its one (padded) step; every later call only its newest step
    assert engine.stats.steps_encoded == 1 + stats.prefetches + (stats.chunks - 1)
    assert engine.stats.steps_reused == stats.chunks
    assert engine.stats.images_encoded == policy.n_cameras * engine.stats.steps_encoded


def test_asynchronous_runner_prefetches_on_the_inference_thread(policy):
    from panoptes.runtime.runner import WallClock

    engine, stats = _run(policy, WallClock(), 1.8, asynchronous=True)
    assert stats.chunks >= 2 and stats.prefetches >= 1
    assert engine.stats.steps_reused >= stats.prefetches


def test_prepared_bf16_encoder_folds_quickgelu_exactly_and_leaves_the_policy_alone():
    from panoptes.config import EncoderConfig
    from panoptes.encoders.base import build_encoder
    from panoptes.policy.inference import prepare_bf16_encoder

    torch.manual_seed(0)
    enc = build_encoder(EncoderConfig(name="clip-vit-b16", weights="random", input_size=32))  # 4 patches: fast
    x = torch.randn(3, 3, 32, 32)
    with torch.no_grad():
        ref = enc(x)
        folded, n = prepare_bf16_encoder(enc, dtype=None)  # the fold alone, fp32
        assert n == 12 and all(type(b.mlp.act) is torch.nn.SiLU for b in folded.backbone.blocks)
        torch.testing.assert_close(folded(x), ref, rtol=1e-4, atol=1e-4)  # the same function
        assert type(enc.backbone.blocks[0].mlp.act).__name__ == "QuickGELU"  # the original untouched
        assert enc.backbone.blocks[0].mlp.fc1.weight.dtype == torch.float32
        fast, _ = prepare_bf16_encoder(enc)
        linears = [m for m in fast.modules() if isinstance(m, torch.nn.Linear)]
        assert linears and all(m.weight.dtype == torch.bfloat16 for m in linears)
        assert fast.backbone.norm.weight.dtype == torch.float32  # norms stay fp32, as under autocast
        with torch.autocast("cpu", dtype=torch.bfloat16):
            got = fast(x).float()
    assert (got - ref).abs().max() < 0.05 * ref.abs().max()  # bf16 rounding only


def test_engine_prepares_its_bf16_encoder_only_off_the_exact_mode(policy):
    obs = stream(policy, 2)[1]
    ref = naive(policy, obs, seed=0)
    bf16 = InferenceEngine(policy, InferenceConfig(precision="bf16"))
    assert bf16.encoder_prepared and bf16._encoder is not policy.encoder
    got = bf16.predict_action(obs, generator=torch.Generator().manual_seed(0))
    assert (got - ref).abs().max() < 0.1
    plain = InferenceEngine(policy, InferenceConfig(precision="bf16", prepare_encoder=False))
    assert not plain.encoder_prepared and not InferenceEngine(policy, InferenceConfig(exact=True)).encoder_prepared
    assert all(p.dtype == torch.float32 for p in policy.parameters())  # the policy is never modified


def test_step_token_keys_and_values_are_computed_once_per_ddim_step(policy):
    engine = InferenceEngine(policy, InferenceConfig(precision="fp32"))
    obs = stream(policy, 3)
    first = engine.predict_action(obs[1], generator=torch.Generator().manual_seed(0))
    assert len(engine._kv._step_kv) == engine.num_inference_steps  # one entry per DDIM step number
    cached = {k: v[0][0] for k, v in engine._kv._step_kv.items()}
    engine.predict_action(obs[2], generator=torch.Generator().manual_seed(0))
    assert len(engine._kv._step_kv) == engine.num_inference_steps
    assert all(engine._kv._step_kv[k][0][0] is t for k, t in cached.items())  # reused, not recomputed
    torch.testing.assert_close(first, naive(policy, obs[1], seed=0), rtol=0, atol=1e-5)


def test_decoder_layer_is_torchs_pre_norm_layer_and_its_cache_path_is_its_forward():
    """``DecoderLayer`` (whose ``forward_cached`` the cached-K/V denoiser runs) is
    ``nn.TransformerDecoderLayer(norm_first=True, gelu, batch_first)`` loaded with the same state_dict,
    in eval mode and, without dropout, in training (gradients too); the step-token K/V joined in front of
    the memory's is the layer on the joined memory."""
    from panoptes.policy.transformer import DecoderLayer, cat_kv

    torch.manual_seed(0)
    d, heads, B, T, L = 32, 4, 3, 8, 9
    ours = DecoderLayer(d, heads, 64, dropout=0.1)
    ours.apply(lambda m: [torch.nn.init.normal_(p, std=0.3) for p in m.parameters(recurse=False)])
    torch_layer = torch.nn.TransformerDecoderLayer(
        d, heads, 64, dropout=0.1, activation="gelu", batch_first=True, norm_first=True
    )
    torch_layer.load_state_dict(ours.state_dict())  # the same keys, strict
    x, memory = torch.randn(B, T, d), torch.randn(B, L, d)
    mask = torch.zeros(B, L, dtype=torch.bool)
    mask[0, 3:] = True
    mask[2, 5] = True
    ours.eval(), torch_layer.eval()
    for m in (mask, None):
        ref = torch_layer(x, memory, memory_key_padding_mask=m)
        torch.testing.assert_close(ours(x, memory, m), ref, rtol=0, atol=1e-5)
        torch.testing.assert_close(ours.forward_cached(x, ours.memory_kv(memory, m)), ref, rtol=0, atol=1e-5)
    joined = cat_kv(ours.memory_kv(memory[:, :1]), ours.memory_kv(memory[:, 1:], mask[:, 1:]))
    torch.testing.assert_close(ours.forward_cached(x, joined), ours(x, memory, mask), rtol=0, atol=1e-5)
    bf16 = ours.in_projections(torch.bfloat16)  # cast once, as the denoiser does under autocast
    with torch.autocast("cpu", torch.bfloat16):
        got = ours.forward_cached(x, ours.memory_kv(memory, mask, bf16), bf16)
    assert (got.float() - ours(x, memory, mask)).abs().max() < 0.05 * ours(x, memory, mask).abs().max()

    for module in (ours, torch_layer):
        module.train()
        for sub in module.modules():
            if isinstance(sub, torch.nn.Dropout):
                sub.p = 0.0
        module.self_attn.dropout = module.multihead_attn.dropout = 0.0
    ref = torch_layer(x, memory, memory_key_padding_mask=mask)
    got = ours(x, memory, mask)
    torch.testing.assert_close(got, ref, rtol=0, atol=1e-5)
    ref.square().sum().backward()
    got.square().sum().backward()
    grads = dict(torch_layer.named_parameters())
    for name, p in ours.named_parameters():
        want = grads[name].grad  # float32 sums in another order: tolerance on the gradient's scale (~400 here)
        torch.testing.assert_close(p.grad, want, rtol=1e-4, atol=1e-6 * float(want.abs().max()), msg=name)
