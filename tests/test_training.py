"""A few real training steps end to end: shards -> windows -> policy -> Lightning -> MLflow -> checkpoint."""

import json
from pathlib import Path

import pytest
import torch

from panoptes.config import load_experiment
from panoptes.data.synthetic import write_synthetic_dataset
from panoptes.robot import get_robot
from panoptes.training.checkpoint import CheckpointError, load_policy, read_checkpoint

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"
CAMERAS = ["head_tip", "head_front", "head_back", "head_left", "head_right"]
TINY = [
    "encoder.name=tiny-cnn",
    "encoder.weights=random",
    "observation.variant=neck",
    "policy.n_layers=1",
    "policy.d_model=32",
    "policy.n_heads=2",
    "policy.d_ff=64",
    "policy.image_dim=16",
    "diffusion.inference_steps=2",
    "data.batch_size=4",
    "data.num_workers=0",
    "train.max_epochs=10",
    "train.max_steps=4",
    "train.progress_bar=false",
    "train.log_every_n_steps=1",
    "optim.warmup_steps=1",
]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic")
    write_synthetic_dataset(
        root, get_robot("robopanoptes"), n_episodes=4, steps=12, image_size=32, cameras=CAMERAS, seed=0, val_every=2
    )
    return root


def tiny_cfg(tmp_path, dataset, *extra):
    overrides = [
        *TINY,
        f"data.path={dataset}",
        f"output_dir={tmp_path / 'runs'}",
        f"tracking.uri=sqlite:///{tmp_path}/mlflow.db",
    ]
    return load_experiment(EXPERIMENTS / "sweep" / "whole_body.yaml", overrides + list(extra))


@pytest.mark.parametrize("feature_cache", [False, True], ids=["images", "feature-cache"])
def test_train_logs_to_mlflow_and_checkpoint_loads(tmp_path, dataset, feature_cache):
    from mlflow.tracking import MlflowClient

    from panoptes.training.fit import train

    cfg = tiny_cfg(
        tmp_path, dataset, f"data.feature_cache={str(feature_cache).lower()}", f"data.cache_dir={tmp_path}/cache"
    )
    result = train(cfg)
    assert result.steps == 4 and result.checkpoint.exists()
    assert "val/loss" in result.metrics and "val/action_mse" in result.metrics
    assert torch.isfinite(torch.tensor(result.metrics["val/loss"]))

    # MLflow: a real sqlite store with the resolved config, metrics and the checkpoint path.
    client = MlflowClient(tracking_uri=cfg.tracking.uri)
    run = client.get_run(result.mlflow_run_id)
    assert run.data.params["encoder.name"] == "tiny-cnn" and run.data.params["policy.T_p"] == "16"
    assert "val/loss" in run.data.metrics and "train/loss_epoch" in run.data.metrics
    assert run.data.tags["panoptes.checkpoint"] == str(result.checkpoint.resolve())
    assert (result.run_dir / "config.yaml").exists()
    assert json.loads((result.run_dir / "summary.json").read_text())["steps"] == 4

    # The checkpoint loads with weights_only, carries config, stats and the EMA weights, and predicts.
    ckpt = read_checkpoint(result.checkpoint)
    assert ckpt["panoptes"]["cameras"] == CAMERAS[1:] and ckpt["panoptes"]["stats"]["joints"]["min"]
    loaded = load_policy(result.checkpoint)
    assert not loaded.policy.training
    obs = {
        "images": torch.zeros(1, 2, 4, 32, 32, 3, dtype=torch.uint8),
        "camera_valid": torch.ones(1, 2, 4, dtype=torch.bool),
        "joints": torch.zeros(1, 2, 9),
    }
    action = loaded.policy.predict_action(obs)
    assert action.shape == (1, 16, 9) and torch.isfinite(action).all()


def test_ema_weights_are_what_the_checkpoint_holds(tmp_path, dataset):
    from panoptes.training.fit import train

    result = train(tiny_cfg(tmp_path, dataset, "tracking.enabled=false", "train.max_steps=6", "optim.lr=0.05"))
    ckpt = read_checkpoint(result.checkpoint)
    # Lightning's EMA callback keeps the raw weights beside the averaged ones; they must differ.
    raw = ckpt.get("current_model_state")
    assert raw is not None, "the checkpoint must be written while the EMA callback is active"
    key = "policy.transformer.head.weight"
    assert not torch.equal(raw[key], ckpt["state_dict"][key])


def test_mismatched_camera_layout_is_refused(tmp_path, dataset):
    import dataclasses

    from panoptes.training.fit import train

    result = train(tiny_cfg(tmp_path, dataset, "tracking.enabled=false", "train.max_steps=1"))
    robot = get_robot("robopanoptes")
    cams = list(robot.cameras)
    cams[1] = dataclasses.replace(cams[1], position=(0.1, 0.0, 0.43))  # a camera moved
    moved = dataclasses.replace(robot, cameras=tuple(cams))
    with pytest.raises(CheckpointError, match="camera layout differ"):
        load_policy(result.checkpoint, robot=moved)


def test_missing_dataset_is_explained(tmp_path):
    from panoptes.training.fit import train

    cfg = tiny_cfg(tmp_path, tmp_path / "nowhere", "tracking.enabled=false")
    with pytest.raises(FileNotFoundError, match="manifest.json"):
        train(cfg)


# ---- checkpoints hold the frozen encoder by identity (name + sha256 of its weights file) -----------------


@pytest.fixture(scope="module")
def encoder_file(tmp_path_factory):
    from panoptes.encoders.tiny import tiny_cnn_backbone

    torch.manual_seed(3)
    path = tmp_path_factory.mktemp("weights") / "tiny.pt"
    torch.save(tiny_cnn_backbone().state_dict(), path)
    return path


@pytest.fixture(scope="module")
def frozen_run(tmp_path_factory, dataset, encoder_file):
    from panoptes.training.fit import train

    tmp = tmp_path_factory.mktemp("frozen-run")
    return train(
        tiny_cfg(tmp, dataset, "tracking.enabled=false", "train.max_steps=2", f"encoder.weights={encoder_file}")
    )


def sha256(path):
    import hashlib

    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def test_frozen_encoder_is_stored_by_identity_and_rebuilt_from_its_file(frozen_run, encoder_file):
    ckpt = read_checkpoint(frozen_run.checkpoint)
    meta = ckpt["panoptes"]
    assert meta["format"] == 2
    assert meta["encoder"] == {
        "name": "tiny-cnn",
        "file": str(encoder_file.resolve()),
        "sha256": sha256(encoder_file),
        "bytes": encoder_file.stat().st_size,
    }
    for key in ("state_dict", "current_model_state"):  # neither the EMA nor the raw weights carry it
        assert not [k for k in ckpt[key] if k.startswith("policy.encoder.")]
        assert "policy.transformer.head.weight" in ckpt[key]

    loaded = load_policy(frozen_run.checkpoint)
    file_state = torch.load(encoder_file, weights_only=True)
    for k, v in loaded.policy.encoder.backbone.state_dict().items():
        assert torch.equal(v, file_state[k])
    assert torch.equal(loaded.policy.transformer.head.weight, ckpt["state_dict"]["policy.transformer.head.weight"])
    assert loaded.policy.encoder.frozen and not loaded.policy.training


def test_a_changed_or_missing_encoder_file_is_refused_naming_both_hashes(tmp_path, frozen_run, encoder_file):
    import shutil

    from panoptes.encoders.tiny import tiny_cnn_backbone

    ckpt = read_checkpoint(frozen_run.checkpoint)
    expected = ckpt["panoptes"]["encoder"]["sha256"]
    moved = tmp_path / "ckpt.ckpt"
    file = tmp_path / "tiny.pt"
    shutil.copy(encoder_file, file)
    ckpt["panoptes"]["encoder"]["file"] = str(file)  # the same checkpoint, pointing at a copy we can spoil
    torch.save(ckpt, moved)
    assert load_policy(moved).policy.encoder.weights_file == file

    torch.manual_seed(4)
    torch.save(tiny_cnn_backbone().state_dict(), file)  # other weights, same architecture
    with pytest.raises(CheckpointError) as e:
        load_policy(moved)
    message = str(e.value)
    assert expected in message and sha256(file) in message and str(file) in message

    file.unlink()
    with pytest.raises(CheckpointError, match=f"{expected}.*missing"):
        load_policy(moved)


def test_format_1_checkpoints_with_the_encoder_inside_still_load(tmp_path, frozen_run, encoder_file):
    ckpt = read_checkpoint(frozen_run.checkpoint)
    file_state = torch.load(encoder_file, weights_only=True)
    ckpt["state_dict"] |= {f"policy.encoder.backbone.{k}": v for k, v in file_state.items()}
    ckpt["panoptes"]["format"] = 1
    del ckpt["panoptes"]["encoder"]
    ckpt["panoptes"]["config"]["encoder"]["weights"] = str(tmp_path / "gone.pt")  # never read: weights inside
    old = tmp_path / "format1.ckpt"
    torch.save(ckpt, old)
    loaded = load_policy(old)
    for k, v in loaded.policy.encoder.backbone.state_dict().items():
        assert torch.equal(v, file_state[k])


def test_resuming_puts_the_frozen_encoder_back_from_its_file(frozen_run):
    from panoptes.training.system import PolicySystem

    ckpt = read_checkpoint(frozen_run.checkpoint)
    cfg = load_policy(frozen_run.checkpoint).cfg
    system = PolicySystem(cfg, get_robot("robopanoptes"), ckpt["panoptes"]["stats"])
    system.on_load_checkpoint(ckpt)  # what Lightning calls before loading the state into the module
    system.load_state_dict(ckpt["current_model_state"], strict=True)
    system.load_state_dict(ckpt["state_dict"], strict=True)


def test_save_checkpoint_writes_what_load_policy_reads(tmp_path, dataset, encoder_file):
    from panoptes.data.statistics import compute_statistics
    from panoptes.policy.model import WholeBodyPolicy
    from panoptes.training.checkpoint import save_checkpoint

    robot = get_robot("robopanoptes")
    obs = {
        "images": torch.randint(0, 256, (1, 2, 4, 32, 32, 3), dtype=torch.uint8),
        "joints": torch.zeros(1, 2, 9),
    }
    stats = compute_statistics(dataset, robot, CAMERAS[1:])
    for weights, by_identity in ((str(encoder_file), True), ("random", False)):
        cfg = tiny_cfg(tmp_path, dataset, f"encoder.weights={weights}")
        policy = WholeBodyPolicy(cfg, robot, stats).eval()
        path = save_checkpoint(tmp_path / f"{weights[-6:]}.ckpt", cfg=cfg, robot=robot, policy=policy, stats=stats)
        ckpt = read_checkpoint(path)
        assert (ckpt["panoptes"]["encoder"] is not None) == by_identity
        assert any(k.startswith("policy.encoder.") for k in ckpt["state_dict"]) != by_identity
        loaded = load_policy(path).policy
        a = policy.predict_action(obs, generator=torch.Generator().manual_seed(0))
        b = loaded.predict_action(obs, generator=torch.Generator().manual_seed(0))
        assert torch.equal(a, b)
