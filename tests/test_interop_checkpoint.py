"""Importing the release's checkpoint: a file in its layout (docs/formats.md §2), built by these tests with
torch.save + dill + OmegaConf; a restricted unpickler; every key accounted for; the forward pass
against an independent re-derivation of the release's (tests/release_reference.py)."""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest
import torch

from panoptes.cli.main import main
from panoptes.interop.release_checkpoint import (
    ReleaseCheckpointError,
    import_release_checkpoint,
    read_release_checkpoint,
)
from panoptes.policy.inference import InferenceConfig, InferenceEngine
from panoptes.policy.release import RELEASE_CAMERAS, ReleasePolicy, lexicographic_camera_order
from panoptes.robot import get_robot
from panoptes.training.checkpoint import load_policy
from release_fixtures import (
    OTHER_MODEL,
    TINY_MODEL,
    mujoco_camera_poses,
    release_cfg,
    release_state_dict,
    write_release_checkpoint,
)
from release_reference import ReleaseReference

TINY = {"n_emb": 64, "vit_width": 48, "vit_depth": 2, "img": 32, "n_layers": 2}


@pytest.fixture(scope="module")
def robot():
    return get_robot("robopanoptes")


@pytest.fixture(scope="module")
def tiny_state():
    return release_state_dict(**TINY, seed=1)


@pytest.fixture(scope="module")
def imported(tiny_state, robot, tmp_path_factory):
    d = tmp_path_factory.mktemp("ckpt")
    model = release_state_dict(**TINY, seed=2)
    src = write_release_checkpoint(d / "sweep.ckpt", model, ema_state=tiny_state, model_name=TINY_MODEL)
    return import_release_checkpoint(src, d / "sweep-panoptes.ckpt", robot)


def test_lexicographic_order_is_the_documented_one():
    assert lexicographic_camera_order(21) == [0, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 1, 20, 2, 3, 4, 5, 6, 7, 8, 9]


def test_every_tensor_is_loaded_and_none_is_missing(imported, tiny_state):
    acc = imported.accounting
    assert acc.ok, acc.summary()
    assert acc.source_keys == len(tiny_state) and acc.placeholders == 3 and acc.loaded == len(tiny_state) - 3
    assert acc.loaded_values == sum(t.numel() for t in tiny_state.values())
    assert imported.global_step == 1234 and imported.epoch == 7 and imported.which == "ema_model"
    loaded = load_policy(imported.out)
    assert isinstance(loaded.policy, ReleasePolicy) and loaded.cfg.policy.arch == "robopanoptes-release"
    assert loaded.policy.camera_names == list(RELEASE_CAMERAS)
    sd = loaded.policy.state_dict()  # the EMA weights, not "model"
    assert torch.equal(sd["step_token.cond_pos_emb"], tiny_state["model.cond_pos_emb"])
    assert torch.equal(
        sd["encoder.backbone.blocks.1.mlp.fc2.weight"],
        tiny_state["obs_encoder.key_model_map.camera0_rgb.blocks.1.mlp.fc2.weight"],
    )
    assert torch.equal(
        sd["normalizer.params_dict.camera_ori.scale"], tiny_state["normalizer.params_dict.camera_ori.scale"]
    )


def test_a_leftover_a_missing_and_a_misshapen_key_are_refused(tiny_state, robot, tmp_path):
    extra = dict(tiny_state, **{"model.cond_obs_emb.weight": torch.zeros(64, 64)})
    with pytest.raises(ReleaseCheckpointError, match=r"1 left over.*model\.cond_obs_emb\.weight"):
        import_release_checkpoint(
            write_release_checkpoint(tmp_path / "a.ckpt", extra, model_name=TINY_MODEL), tmp_path / "a.out", robot
        )
    fewer = {k: v for k, v in tiny_state.items() if k != "model.head.bias"}
    with pytest.raises(ReleaseCheckpointError, match=r"1 missing.*transformer\.head\.bias"):
        import_release_checkpoint(
            write_release_checkpoint(tmp_path / "b.ckpt", fewer, model_name=TINY_MODEL), tmp_path / "b.out", robot
        )
    wrong = dict(tiny_state, **{"model.ln_f.bias": torch.zeros(63)})
    with pytest.raises(ReleaseCheckpointError, match="1 of the wrong shape"):
        import_release_checkpoint(
            write_release_checkpoint(tmp_path / "c.ckpt", wrong, model_name=TINY_MODEL), tmp_path / "c.out", robot
        )
    assert not list(tmp_path.glob("*.out"))


class _Payload:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


def test_the_unpickler_refuses_code_and_names_the_class(tmp_path):
    marker = tmp_path / "ran"
    path = tmp_path / "evil.ckpt"
    torch.save({"cfg": _Payload(marker), "state_dicts": {}}, path)
    with pytest.raises(ReleaseCheckpointError, match=r"'io\.open'.*refusing"):
        read_release_checkpoint(path)
    assert not marker.exists()
    torch.save({"cfg": {}, "state_dicts": {"x": torch.nn.Linear(2, 2)}}, tmp_path / "module.ckpt")
    with pytest.raises(ReleaseCheckpointError, match=r"torch\.nn\.modules\.linear\.Linear"):
        read_release_checkpoint(tmp_path / "module.ckpt")


def test_the_config_comes_back_as_plain_data(imported, tmp_path):
    ckpt = read_release_checkpoint(write_release_checkpoint(tmp_path / "x.ckpt", {}))
    assert list(ckpt.cfg)[:4] == ["name", "_target_", "task_name", "shape_meta"]
    assert ckpt.cfg["policy"]["noise_scheduler"]["beta_schedule"] == "squaredcos_cap_v2"
    assert ckpt.cfg["shape_meta"]["obs"]["camera_pos"]["shape"] == [21, 3]  # a ListConfig
    assert any("head count" in n for n in imported.notes)


def _inputs(robot, B=2, T=2, side=32, seed=0):
    """The same observation as panoptes sees it and as the release's policy took it."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(-0.8, 0.8, (B, T, robot.n_joints))
    rgb = rng.integers(0, 256, (B, T, len(RELEASE_CAMERAS), side, side, 3), dtype=np.uint8)
    pos, ori = mujoco_camera_poses(robot, q.reshape(-1, robot.n_joints))  # MuJoCo, as the authors' poses
    ours = {"images": torch.from_numpy(rgb), "joints": torch.from_numpy(q).float()}
    bgr = torch.from_numpy(rgb[..., ::-1].copy()).permute(0, 1, 2, 5, 3, 4).float() / 255  # (B, T, N, 3, H, W)
    theirs = {f"camera{i}_rgb": bgr[:, :, i] for i in range(len(RELEASE_CAMERAS))}
    theirs["joint_pos"] = torch.from_numpy(q + math.pi).float()
    theirs["camera_pos"] = torch.from_numpy(pos.reshape(B, T, -1, 3)).float()
    theirs["camera_ori"] = torch.from_numpy(ori.reshape(B, T, -1, 6)).float()
    return ours, theirs


def test_forward_pass_matches_the_release_derivation(imported, tiny_state, robot):
    policy = load_policy(imported.out).policy
    ref = ReleaseReference(tiny_state, model_name=TINY_MODEL, n_heads=8)
    ours, theirs = _inputs(robot)
    with torch.no_grad():
        memory, mask = policy.observation_memory(ours)
    want = ref.condition(theirs) + tiny_state["model.cond_pos_emb"][:, :44]
    assert memory.shape == (2, 44, 64) and not mask.any()
    torch.testing.assert_close(memory, want, atol=2e-5, rtol=1e-4)

    noise = torch.randn(2, 16, 9, generator=torch.Generator().manual_seed(5))
    expected = ref.predict_action(theirs, noise) - math.pi  # model radians
    got = policy.predict_action(ours, generator=torch.Generator().manual_seed(5))
    torch.testing.assert_close(got, expected, atol=1e-4, rtol=1e-4)
    for config in (InferenceConfig(exact=True), InferenceConfig(precision="fp32")):  # module path; cached K/V
        engine = InferenceEngine(policy, config)
        out = engine.predict_action({k: v.numpy() for k, v in ours.items()}, generator=torch.Generator().manual_seed(5))
        torch.testing.assert_close(out, expected, atol=1e-4, rtol=1e-4)

    policy.image_order.copy_(torch.arange(21))  # panoptes' own pairing: the test notices
    with torch.no_grad():
        assert (policy.observation_memory(ours)[0] - want).abs().max() > 0.01  # 500x the tolerance above


def test_the_vit_is_the_model_the_cfg_names_with_its_layernorm_eps(imported, tiny_state, robot):
    """The class features of the imported ViT against timm's own build of the named model; with timm's
    default ViT LayerNorm (eps 1e-6) instead of CLIP's (1e-5) they are 300x the tolerance apart."""
    policy = load_policy(imported.out).policy
    ref = ReleaseReference(tiny_state, model_name=TINY_MODEL, n_heads=8)
    x = torch.rand(6, 3, 32, 32, generator=torch.Generator().manual_seed(3))  # normalised BGR, any values
    with torch.no_grad():
        ours, theirs = policy.encoder(x), ref.vit(x)[:, 0]
    torch.testing.assert_close(ours, theirs, atol=1e-5, rtol=1e-5)
    assert {m.eps for m in policy.encoder.modules() if isinstance(m, torch.nn.LayerNorm)} == {1e-5}
    assert any("LayerNorm eps 1e-05" in n and TINY_MODEL in n for n in imported.notes), imported.notes


def test_another_vit_shape_is_built_from_the_cfg(robot, tmp_path):
    """Width 32, one block, 4 heads, patch 8: what the cfg's model name says, not a list of known widths."""
    shape = {"n_emb": 64, "vit_width": 32, "vit_depth": 1, "vit_patch": 8, "img": 32, "n_layers": 1}
    state = release_state_dict(**shape, seed=4)
    src = write_release_checkpoint(tmp_path / "other.ckpt", state, model_name=OTHER_MODEL)
    result = import_release_checkpoint(src, tmp_path / "other-panoptes.ckpt", robot)
    assert result.accounting.ok, result.accounting.summary()
    policy = load_policy(result.out).policy
    ref = ReleaseReference(state, model_name=OTHER_MODEL, n_heads=8)
    ours, theirs = _inputs(robot, seed=1)
    with torch.no_grad():
        memory, _ = policy.observation_memory(ours)
    torch.testing.assert_close(
        memory, ref.condition(theirs) + state["model.cond_pos_emb"][:, :44], atol=2e-5, rtol=1e-4
    )
    assert policy.encoder.backbone.blocks[0].attn.num_heads == 4


@pytest.mark.parametrize(
    "model_name,match",
    [
        ("vit_nonexistent_patch16_224.openai", r"'vit_nonexistent_patch16_224\.openai'.*has no model"),
        ("resnet18.a1_in1k", r"'resnet18\.a1_in1k' builds a timm ResNet, not a ViT"),
        ("vit_base_patch16_clip_224.openai", r"'vit_base_patch16_clip_224\.openai'.*not that model's: width 48 "
                                             r"\(the model's 768\), depth 2 \(the model's 12\)"),
        (OTHER_MODEL, rf"'{OTHER_MODEL}'.*width 48 \(the model's 32\)"),
    ],
)  # fmt: skip
def test_an_image_model_that_cannot_be_built_is_refused_with_its_name(tiny_state, robot, tmp_path, model_name, match):
    src = write_release_checkpoint(tmp_path / "x.ckpt", tiny_state, model_name=model_name)
    with pytest.raises(ReleaseCheckpointError, match=match):
        import_release_checkpoint(src, tmp_path / "x.out", robot)
    assert not (tmp_path / "x.out").exists()


def test_a_cfg_without_a_model_name_uses_the_release_default_and_says_so(tiny_state, robot, tmp_path):
    cfg = release_cfg()
    del cfg["policy"]["obs_encoder"]["model_name"]
    src = write_release_checkpoint(tmp_path / "x.ckpt", tiny_state, cfg=cfg)
    with pytest.raises(ReleaseCheckpointError, match=r"'vit_base_patch16_clip_224\.openai'.*width 48"):
        import_release_checkpoint(src, tmp_path / "x.out", robot)


def test_the_imported_policy_runs_in_sim_eval(imported, tmp_path):
    from panoptes.sim.evaluate import EvalConfig, evaluate

    cfg = EvalConfig(task="sweep-easy", episodes=1, width=32, height=32, task_overrides={"episode_seconds": 1.0},
                     out_dir=str(tmp_path), sheets=False)  # fmt: skip
    result = evaluate(str(imported.out), cfg)
    ep = result["episodes"][0]
    assert ep["stats"]["chunks"] >= 1 and np.isfinite(ep["score"])


def test_cli_checkpoint_import(tiny_state, tmp_path, capsys):
    src = write_release_checkpoint(tmp_path / "sweep.ckpt", tiny_state, model_name=TINY_MODEL)
    assert main(["checkpoint", "import", "robopanoptes", str(src), "--out", str(tmp_path / "p.ckpt")]) == 0
    text = capsys.readouterr().out
    assert "0 left over, 0 missing" in text and (tmp_path / "p.ckpt").exists()


@pytest.mark.slow
def test_paper_size_checkpoint_accounting(robot, tmp_path):
    state = release_state_dict()
    assert len(state) == 446 and sum(t.numel() for t in state.values()) == 152_331_297
    result = import_release_checkpoint(write_release_checkpoint(tmp_path / "s.ckpt", state), tmp_path / "o.ckpt", robot)
    acc = result.accounting
    assert acc.ok and acc.loaded == 443 and acc.placeholders == 3 and acc.loaded_values == 152_331_297
    print(acc.summary())


def test_refused_globals_are_the_documented_ones():
    from panoptes.interop.release_checkpoint import ALLOWED_GLOBALS

    documented = {
        "_codecs.encode", "collections.OrderedDict", "collections.defaultdict", "dill._dill._load_type",
        "omegaconf.base.ContainerMetadata", "omegaconf.base.Metadata", "omegaconf.dictconfig.DictConfig",
        "omegaconf.listconfig.ListConfig", "omegaconf.nodes.AnyNode", "torch._utils._rebuild_tensor_v2", "typing.Any",
    }  # fmt: skip
    assert documented <= set(ALLOWED_GLOBALS)
    assert not any(name.startswith(("os.", "posix.", "builtins.", "subprocess.")) for name in ALLOWED_GLOBALS)
    with pytest.raises(pickle.UnpicklingError):
        from panoptes.interop.release_checkpoint import _load_type

        _load_type("FunctionType")
