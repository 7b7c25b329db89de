"""Every experiment file parses, names registered choices, and builds; the paper config matches the paper."""

from pathlib import Path

import pytest

from panoptes.cli.train_cmd import describe
from panoptes.config import ExperimentConfig, load_experiment

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"
FILES = sorted(p for p in EXPERIMENTS.rglob("*.yaml") if p.name not in ("base.yaml", "cpu.yaml"))
PAPER_ROWS = {
    "sweep": {"whole_body", "top_down", "head", "neck", "resnet_scratch", "no_pose", "no_blink", "cpu"},
    "unbox": {"whole_body", "top_down", "head", "no_pose", "no_blink", "cpu"},
    "stow": {"whole_body", "top_down", "head", "no_pose", "no_blink", "cpu"},
}


def test_every_paper_row_has_a_file():
    for task, rows in PAPER_ROWS.items():
        assert {p.stem for p in (EXPERIMENTS / task).glob("*.yaml")} >= rows, task


@pytest.mark.parametrize("path", FILES, ids=lambda p: f"{p.parent.name}/{p.stem}")
def test_experiment_loads_and_builds(path):
    text = path.read_text().splitlines()
    assert text[0].startswith("# Paper row:") or text[0].startswith("# The whole-body policy"), "header names the row"
    assert any("panoptes train --experiment" in line for line in text[:3]), "header gives the command"
    cfg = load_experiment(path)
    assert isinstance(cfg, ExperimentConfig) and cfg.task == path.parent.name
    # Build cheaply: shrink the decoder; the encoder/pose/variant choices are what we check here.
    cfg.policy.n_layers, cfg.policy.d_model, cfg.policy.n_heads, cfg.policy.d_ff, cfg.policy.image_dim = (
        1,
        64,
        4,
        64,
        32,
    )
    if cfg.encoder.name in ("clip-vit-b16", "dino-vit-b16"):
        cfg.encoder.name = "tiny-cnn"
    info = describe(cfg)
    n = len(info["cameras"])
    assert info["cond_tokens"] == n * cfg.policy.T_o + cfg.policy.T_o + 1


def test_paper_configuration_described():
    info = describe(load_experiment(EXPERIMENTS / "sweep" / "whole_body.yaml"))
    assert info["cond_tokens"] == 21 * 2 + 2 + 1 == 45
    assert info["action_shape"] == [16, 9]
    d, ff, L = 768, 3072, 7
    # Each pre-norm decoder layer: self-attn (4 d^2 + 4 d), cross-attn (same), FFN (2 d ff + d + ff), 3 LayerNorms.
    per_layer = 2 * (4 * d * d + 4 * d) + (2 * d * ff + d + ff) + 3 * 2 * d
    decoder = L * per_layer
    # projections: image 768->384, pose 3->192 and 6->192, joints 9->768, action in/out, step MLP...
    assert decoder < info["params_trainable"] < decoder + 8_000_000, info["params_trainable"]
    assert info["params_frozen"] > 80_000_000  # the frozen CLIP ViT-B/16 image tower (~86M)


def test_variant_deltas_change_only_what_they_say():
    base = load_experiment(EXPERIMENTS / "sweep" / "whole_body.yaml").to_dict()
    for name, key, value in [
        ("no_pose", ("pose", "name"), "none"),
        ("no_blink", ("blink", "p"), 0.0),
        ("top_down", ("observation", "variant"), "top-down"),
        ("neck", ("observation", "variant"), "neck"),
    ]:
        other = load_experiment(EXPERIMENTS / "sweep" / f"{name}.yaml").to_dict()
        assert other[key[0]][key[1]] == value
        other[key[0]][key[1]] = base[key[0]][key[1]]
        other["name"] = base["name"]
        assert other == base, name


def test_cpu_profile_keeps_variant_changes():
    cfg = load_experiment(EXPERIMENTS / "sweep" / "resnet_scratch.yaml", profiles=[EXPERIMENTS / "cpu.yaml"])
    assert cfg.encoder.name == "resnet34-scratch" and not cfg.encoder.frozen and not cfg.data.feature_cache
    assert cfg.policy.d_model == 256  # from the profile


def test_bad_values_are_explained(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(f"inherit: {EXPERIMENTS / 'base.yaml'}\npolicy: {{T_a: 40}}\n")
    with pytest.raises(ValueError, match=r"policy.T_a must be in \[1, T_p=16\], got 40"):
        load_experiment(bad)
    bad.write_text(f"inherit: {EXPERIMENTS / 'base.yaml'}\nblink: {{mode: grey}}\n")
    with pytest.raises(ValueError, match="mask"):
        load_experiment(bad)
    bad.write_text(f"inherit: {EXPERIMENTS / 'base.yaml'}\nencoder: {{name: vit-huge}}\n")
    with pytest.raises(KeyError, match="known encoders"):
        load_experiment(bad)
    with pytest.raises(ValueError, match="key.sub=value"):
        load_experiment(EXPERIMENTS / "base.yaml", ["nonsense"])


def test_fixed_choices_are_str_enums_checked_when_the_config_is_read():
    from enum import StrEnum

    from panoptes.config import DiffusionConfig, FeaturePrecision, LRSchedule, PredictionType

    cfg = load_experiment(EXPERIMENTS / "base.yaml", ["diffusion.prediction_type=sample", "optim.schedule=constant"])
    assert cfg.diffusion.prediction_type is PredictionType.SAMPLE and cfg.optim.schedule is LRSchedule.CONSTANT
    assert cfg.data.feature_precision is FeaturePrecision.FP32 and isinstance(cfg.diffusion.beta_schedule, StrEnum)
    assert cfg.to_dict()["diffusion"]["prediction_type"] == "sample"  # plain values in saved configs
    with pytest.raises(ValueError, match=r"diffusion.prediction_type must be one of \['epsilon', 'sample', 'v_pr"):
        load_experiment(EXPERIMENTS / "base.yaml", ["diffusion.prediction_type=eps"])
    with pytest.raises(
        ValueError, match=r"data.feature_precision must be one of \['fp32', 'bf16', 'auto'\], got 'fp16'"
    ):
        load_experiment(EXPERIMENTS / "base.yaml", ["data.feature_precision=fp16"])
    with pytest.raises(ValueError, match="diffusion.beta_schedule must be one of"):  # built directly, too
        DiffusionConfig(beta_schedule="cosine")


def test_a_value_that_fits_no_alternative_says_why_for_each():
    with pytest.raises(ValueError) as e:
        load_experiment(EXPERIMENTS / "base.yaml", ["train.devices=[1, 2]"])
    message = str(e.value)
    assert "train.devices: [1, 2] fits none of" in message
    assert "train.devices must be an integer, got [1, 2]" in message and "must be a string" in message
