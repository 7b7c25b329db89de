"""``panoptes.keys``: the real producers build exactly the TypedDicts' keys, and no module slides back
to string literals for them. Tiny data: 3 episodes x ~8 steps x 4 cameras at 32x32, a tiny-cnn policy."""

from __future__ import annotations

import ast
import json
import tarfile
from pathlib import Path

import numpy as np
import pytest
import torch

from panoptes import keys
from panoptes.config import experiment_from_dict
from panoptes.data.datamodule import DemoDataModule
from panoptes.data.schema import META_FIELD
from panoptes.data.statistics import compute_statistics
from panoptes.data.synthetic import write_synthetic_dataset
from panoptes.interfaces import Frame, JointState
from panoptes.policy.model import WholeBodyPolicy
from panoptes.robot import get_robot
from panoptes.runtime.observer import ObservationAssembler
from panoptes.runtime.runner import policy_input

NECK = ["head_front", "head_back", "head_left", "head_right"]
SRC = Path(keys.__file__).parent


def fields(typed_dict) -> set[str]:
    return set(typed_dict.__annotations__)


@pytest.fixture(scope="module")
def robot():
    return get_robot("robopanoptes")


@pytest.fixture(scope="module")
def dataset(robot, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("keys-demo")
    write_synthetic_dataset(root, robot, 3, [8, 7, 6], 32, cameras=NECK, seed=1, val_every=3, dropout=0.2)
    return root


def experiment(root: Path, **data):
    return experiment_from_dict(
        {
            "name": "keys-test",
            "encoder": {"name": "tiny-cnn", "weights": "random", "input_size": 16},
            "observation": {"variant": "neck"},
            "policy": {
                **{"T_o": 2, "T_p": 4, "T_a": 2, "n_layers": 1, "d_model": 32, "n_heads": 2},
                **{"d_ff": 64, "image_dim": 16, "dropout": 0.0},
            },
            "data": {"path": str(root), "batch_size": 2, "num_workers": 0, "shuffle_buffer": 4, **data},
        }
    )


@pytest.fixture(scope="module")
def policy(dataset, robot) -> WholeBodyPolicy:
    torch.manual_seed(0)
    return WholeBodyPolicy(experiment(dataset), robot, compute_statistics(dataset, robot, NECK))


def test_constants_name_the_typed_dict_fields():
    common = {keys.CAMERA_VALID, keys.JOINTS, keys.ACTION, keys.EPISODE, keys.T}
    assert fields(keys.ImageBatch) == common | {keys.IMAGES}
    assert fields(keys.FeatureBatch) == common | {keys.FEATURES}
    assert fields(keys.RuntimeObservation) == {keys.IMAGES, keys.CAMERA_VALID, keys.JOINTS}
    assert keys.PolicyObservation.__required_keys__ == {keys.JOINTS}
    assert keys.PolicyObservation.__optional_keys__ == {keys.IMAGES, keys.FEATURES, keys.CAMERA_VALID}
    assert fields(keys.LossOutput) == {keys.LOSS, keys.BLINK_RATE}
    assert list(keys.StatsDict.__annotations__) == list(keys.STATS_KEYS)
    assert fields(keys.StepMeta) == {
        *(keys.META_EPISODE, keys.META_INDEX, keys.META_TIMESTAMP, keys.JOINTS, keys.ACTION),
        *(keys.CAM_TIMESTAMP, keys.CAM_VALID),
    }
    assert fields(keys.Sidecar) == {keys.SIDECAR_ENTRY, keys.JOINTS}
    assert fields(keys.CachedSteps) == set(keys.CACHED_STEP_ARRAYS)


def test_image_batches_hold_the_typed_dict_keys_and_train_the_policy(dataset, robot, policy):
    dm = DemoDataModule(experiment(dataset), robot)
    dm.setup("fit")
    loader = dm.train_dataloader()
    batch = next(iter(loader))
    assert set(batch) == fields(keys.ImageBatch)
    assert batch[keys.IMAGES].dtype == torch.uint8 and batch[keys.IMAGES].shape == (2, 2, 4, 32, 32, 3)
    assert batch[keys.CAMERA_VALID].dtype == torch.bool and batch[keys.JOINTS].shape == (2, 2, robot.n_joints)
    assert batch[keys.ACTION].shape == (2, 4, robot.n_joints) and batch[keys.T].dtype == torch.int64
    # inside a worker the slot's counts ride along; WindowLoader takes them off
    slot = next(iter(loader.dataset.iter_slot(loader.dataset.plan())))
    assert set(slot) == fields(keys.ImageBatch) | {keys.LOADER_STATS}
    out = policy.compute_loss(batch)
    assert set(out) == fields(keys.LossOutput) and torch.isfinite(out[keys.LOSS])


def test_feature_batches_hold_the_typed_dict_keys(dataset, robot, policy, tmp_path):
    cfg = experiment(dataset, feature_cache=True, cache_dir=str(tmp_path))
    dm = DemoDataModule(cfg, robot, encoder=policy.encoder)
    dm.prepare_data()
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    assert set(batch) == fields(keys.FeatureBatch)
    assert batch[keys.FEATURES].dtype == torch.float32
    assert torch.isfinite(policy.compute_loss(batch)[keys.LOSS])
    episode = dm.feature_cache.episodes[0].path
    assert {p.stem for p in episode.glob("*.npy")} == {keys.FEATURES, *keys.CACHED_STEP_ARRAYS}


def test_shard_meta_sidecar_and_stats_hold_the_typed_dict_keys(dataset, robot):
    shard = sorted(dataset.glob("*.tar"))[0]
    with tarfile.open(shard) as tar:
        member = next(m for m in tar if m.name.endswith("." + META_FIELD))
        meta = json.loads(tar.extractfile(member).read())
    assert set(meta) == fields(keys.StepMeta)
    sidecar = json.loads(shard.with_suffix(".json").read_text())
    assert set(sidecar) == fields(keys.Sidecar)
    stats = compute_statistics(dataset, robot, NECK).to_dict()
    assert list(stats) == list(keys.STATS_KEYS) and all(set(r) == fields(keys.RangeDict) for r in stats.values())


class _Robot:
    camera_names = NECK

    def latest_frames(self):
        return [Frame(camera=c, timestamp=0.0, image=np.full((32, 32, 3), 9 * i, np.uint8)) for i, c in enumerate(NECK)]

    def read_joints(self):
        return JointState(timestamp=0.0, position=np.linspace(-0.2, 0.2, get_robot("robopanoptes").n_joints))


class _Clock:
    def now(self) -> float:
        return 0.0

    def sleep_until(self, t: float) -> None:
        pass


def test_runtime_observation_holds_the_typed_dict_keys_and_drives_the_policy(policy):
    source = _Robot()
    assembler = ObservationAssembler(source, source, NECK, policy.T_o, _Clock())
    assembler.sample()
    obs = assembler.observation()
    assert set(obs) == fields(keys.RuntimeObservation)
    assert obs[keys.IMAGES].shape == (1, policy.T_o, 4, 32, 32, 3) and obs[keys.CAMERA_VALID].dtype == bool
    tensors = policy_input(obs)
    assert set(tensors) <= fields(keys.PolicyObservation)
    actions = policy.predict_action(tensors, num_inference_steps=2)
    assert actions.shape == (1, policy.T_p, policy.n_joints)


# ---- no literals ---------------------------------------------------------------------------------------

# Outside formats keep their own names (LeRobot's, the robot layout YAML's); keys.py defines the values.
EXCLUDED = ("keys.py", "interop/", "robot/layout.py")
# Too common to police everywhere ("index" also names corruption records, ...): only in the shard code.
SHARD_ONLY = {keys.META_INDEX, keys.META_TIMESTAMP, keys.SIDECAR_ENTRY}
SHARD_MODULES = ("data/writer.py", "data/reader.py", "data/validate.py", "data/statistics.py")
MARKER = "# not a key"  # on the literal's line or the line above: the same text meaning something else


def contract_values() -> set[str]:
    return {v for k, v in vars(keys).items() if k.isupper() and isinstance(v, str)}


def literal_keys(path: Path, values: set[str], root: Path = SRC) -> list[str]:
    lines = path.read_text().splitlines()
    found = []
    tree = ast.parse("\n".join(lines))
    text = {id(c) for f in ast.walk(tree) if isinstance(f, ast.JoinedStr) for c in f.values}  # f-string pieces
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Constant)
            and isinstance(node.value, str)
            and node.value in values
            and id(node) not in text
        ):
            here = lines[node.lineno - 1]
            above = lines[node.lineno - 2] if node.lineno > 1 else ""
            if MARKER not in here and not above.strip().startswith(MARKER):
                found.append(f"{path.relative_to(root)}:{node.lineno}: {node.value!r}")
    return found


def test_the_scan_finds_a_literal(tmp_path):
    probe = tmp_path / "probe.py"
    probe.write_text(
        'x = {"joints": 1}\ny = "joints"  # not a key: other\n# not a key\nz = "action"\nw = f"{x}action"\n'
    )
    assert literal_keys(probe, contract_values(), tmp_path) == ["probe.py:1: 'joints'"]


def test_no_module_spells_a_contract_key_as_a_literal():
    values = contract_values()
    assert {"images", "camera_valid", "joints", "action", "features", "_stats", "pose"} <= values
    found = []
    for path in sorted(SRC.rglob("*.py")):
        rel = path.relative_to(SRC).as_posix()
        if rel.startswith(EXCLUDED):
            continue
        found += literal_keys(path, values if rel in SHARD_MODULES else values - SHARD_ONLY)
    assert not found, (
        "use the panoptes.keys constants (or mark another meaning with '# not a key: why'):\n" + "\n".join(found)
    )
