"""The data pipeline: writer atomicity, windows and their split, reader errors, statistics, feature
cache, datamodule batches. Small datasets (a few episodes x ~12 steps x 4 cameras at 32x32)."""

from __future__ import annotations

import collections
import dataclasses
import io
import json
import logging
import os
import shutil
import tarfile
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from panoptes.config import DataConfig, ExperimentConfig, ObservationConfig, PolicyConfig, TrainConfig
from panoptes.data.datamodule import DemoDataModule
from panoptes.data.feature_dataset import FeatureWindows
from panoptes.data.features import CacheSettings, build_feature_cache
from panoptes.data.plan import WindowSpec, batches_per_rank, plan_slot
from panoptes.data.reader import (
    CorruptSampleError,
    CorruptShardError,
    episode_sources,
    iter_step_chunks,
)
from panoptes.data.schema import StepRecord
from panoptes.data.statistics import NormalizerStats, compute_statistics
from panoptes.data.synthetic import gradient_images, write_synthetic_dataset
from panoptes.data.validate import validate_dataset
from panoptes.data.windows import ImageWindows, WindowLoader
from panoptes.data.writer import MANIFEST, ShardWriter, read_manifest
from panoptes.interfaces import Frame
from panoptes.robot import get_robot
from panoptes.robot.kinematics import CameraKinematics

NECK = ["head_front", "head_back", "head_left", "head_right"]  # the "neck" variant's cameras
LENGTHS = [12, 9, 14, 11]  # episode 3 is val (val_every=4)
SPEC = WindowSpec(T_o=2, T_p=4, pad_after=1)


@pytest.fixture(scope="module")
def robot():
    return get_robot("robopanoptes")


@pytest.fixture(scope="module")
def dataset(robot, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("demo")
    write_synthetic_dataset(root, robot, len(LENGTHS), LENGTHS, 32, cameras=NECK, seed=3, val_every=4, dropout=0.1)
    return root


@pytest.fixture
def copy(dataset, tmp_path) -> Path:
    """A private copy for tests that damage or extend the data."""
    return Path(shutil.copytree(dataset, tmp_path / "data"))


def steps_of(root: Path, episode: int) -> dict[str, np.ndarray]:
    """Ground truth of one episode straight from the reader: images (L, N, H, W, 3), joints, action, valid."""
    chunks = list(iter_step_chunks(episode_sources(root)[episode], NECK, decode_batch=64))
    return {
        "images": np.stack([im for c in chunks for im in c.images]),
        "joints": np.concatenate([c.joints for c in chunks]),
        "action": np.concatenate([c.action for c in chunks]),
        "valid": np.concatenate([c.camera_valid for c in chunks]),
    }


def image_windows(root: Path, **kw) -> ImageWindows:
    sources = [s for s in episode_sources(root) if s.split == "train"]
    args = dict(sources=sources, cameras=NECK, spec=SPEC, batch_size=3, shuffle=True, seed=7, shuffle_buffer=5)
    return ImageWindows(**{**args, **kw})


def slot_ids(ds, world_size: int, workers: int, **kw) -> tuple[collections.Counter, list[int], list]:
    """Run every (rank, worker) slot in-process; (episode, t) counts, batches per rank, slot stats."""
    seen: collections.Counter = collections.Counter()
    per_rank, stats = [], []
    for rank in range(world_size):
        ds.rank, ds.world_size = rank, world_size
        n = 0
        for worker in range(workers):
            for batch in ds.iter_slot(ds.plan(worker, workers)):
                n += 1
                seen.update(zip(batch["episode"].tolist(), batch["t"].tolist()))
                last = batch["_stats"]
            stats.append(last)
        per_rank.append(n)
    return seen, per_rank, stats


def all_windows(ds) -> set[tuple[int, int]]:
    return {(e, t) for e, n in enumerate(ds.windows_per_episode) for t in range(n)}


# ---- writer ------------------------------------------------------------------------------------------


def _step(robot, episode_id: str, i: int, cameras: list[str]) -> StepRecord:
    img = np.full((8, 8, 3), i, np.uint8)
    frames = tuple(Frame(camera=c, timestamp=0.1 * i, image=img) for c in cameras)
    q = np.full(robot.n_joints, 0.01 * i)
    return StepRecord(episode_id=episode_id, index=i, timestamp=0.1 * i, frames=frames, joints=q, action=q)


def test_writer_exception_mid_episode_keeps_earlier_episodes_and_leaves_no_partial_shard(robot, tmp_path):
    cams = ["head_tip"]
    w = ShardWriter(tmp_path, robot=robot, cameras=cams)
    with w.episode() as ep:
        for i in range(3):
            ep.add(_step(robot, ep.episode_id, i, cams))
    before = (tmp_path / "ep000000.tar").read_bytes()
    with pytest.raises(RuntimeError, match="boom"):
        with w.episode() as ep:
            ep.add(_step(robot, ep.episode_id, 0, cams))
            raise RuntimeError("boom")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ep000000.json", "ep000000.tar", MANIFEST]
    assert (tmp_path / "ep000000.tar").read_bytes() == before
    assert read_manifest(tmp_path)["splits"]["train"] == ["ep000000"]
    assert validate_dataset(tmp_path, robot).ok


def test_writer_reopen_appends_and_rebuilds_a_deleted_manifest(robot, tmp_path):
    cams = ["head_tip"]
    for _ in range(2):  # two sessions
        w = ShardWriter(tmp_path, robot=robot, cameras=cams)
        with w.episode() as ep:
            for i in range(2):
                ep.add(_step(robot, ep.episode_id, i, cams))
    m = read_manifest(tmp_path)
    assert [e["id"] for e in m["episodes"]] == ["ep000000", "ep000001"] and m["n_steps"] == 4
    (tmp_path / MANIFEST).unlink()
    ShardWriter(tmp_path, robot=robot, cameras=cams)
    assert read_manifest(tmp_path)["episodes"] == m["episodes"]
    with pytest.raises(ValueError, match="cameras"):
        ShardWriter(tmp_path, robot=robot, cameras=["head_front"])


# ---- reader and windows ------------------------------------------------------------------------------


def test_decoded_images_are_rgb_and_follow_the_joints(dataset, robot):
    truth = steps_of(dataset, 0)
    q = np.asarray(json.loads((dataset / "ep000000.json").read_text())["joints"])
    idx = [robot.camera_names.index(c) for c in NECK]
    for i in (0, 7):
        want = gradient_images(q[i], robot, idx, (32, 32)).astype(float)  # (N, H, W, 3) RGB
        got = truth["images"][i].astype(float)
        ok = truth["valid"][i]  # dropped frames are black
        assert np.abs(got[ok] - want[ok]).mean() < 4  # JPEG noise only; BGR would swap red and blue
        assert np.abs(got[ok] - want[ok][..., ::-1]).mean() > 20


def test_window_times_and_padding_at_episode_edges(dataset):
    assert [SPEC.n_windows(L) for L in (1, 2, 4, 12)] == [1, 1, 2, 10]  # t_max = max(0, min(L-1, L-T_p+pad_after))
    assert SPEC.obs_steps(0, 12).tolist() == [0, 0] and SPEC.action_steps(9, 12).tolist() == [9, 10, 11, 11]
    truth = steps_of(dataset, 0)
    L = LENGTHS[0]
    ds = image_windows(dataset, shuffle=False, shuffle_buffer=0, batch_size=64)
    batch = next(iter(ds))
    assert batch["t"].tolist()[: SPEC.n_windows(L)] == list(range(SPEC.n_windows(L)))  # unshuffled: episode 0 first
    for b, t in enumerate(batch["t"].tolist()[: SPEC.n_windows(L)]):
        obs, act = SPEC.obs_steps(t, L), SPEC.action_steps(t, L)
        assert np.array_equal(batch["images"][b].numpy(), truth["images"][obs])
        assert np.allclose(batch["joints"][b].numpy(), truth["joints"][obs])
        assert np.allclose(batch["action"][b].numpy(), truth["action"][act])
        assert np.array_equal(batch["camera_valid"][b].numpy(), truth["valid"][obs])
    first, last = 0, SPEC.n_windows(L) - 1
    assert torch.equal(batch["images"][first, 0], batch["images"][first, 1])  # o_{-1} repeats o_0
    assert torch.equal(batch["action"][last, -1], batch["action"][last, -2])  # a_L repeats a_{L-1}
    # synthetic actions lead the joints by one step
    assert np.allclose(truth["action"][:-1], truth["joints"][1:], atol=1e-6)


@pytest.mark.parametrize("world_size,workers,batch_size", [(1, 1, 3), (2, 2, 3), (3, 2, 2), (2, 3, 5), (4, 1, 4)])
def test_plan_gives_every_window_once_and_equal_batch_counts(world_size, workers, batch_size):
    counts = [10, 7, 13, 1, 5]
    for epoch in (0, 1):
        seen = collections.Counter()
        for rank in range(world_size):
            plans = [
                plan_slot(
                    counts,
                    batch_size=batch_size,
                    rank=rank,
                    world_size=world_size,
                    worker=k,
                    num_workers=workers,
                    seed=1,
                    epoch=epoch,
                )
                for k in range(workers)
            ]
            assert sum(len(p.batch_sizes) for p in plans) == batches_per_rank(sum(counts), world_size, batch_size)
            assert all(1 <= s <= batch_size for p in plans for s in p.batch_sizes)
            for p in plans:
                assert sum(s.t_stop - s.t_start for s in p.segments) == p.n_windows
                seen.update((s.episode, t) for s in p.segments for t in range(s.t_start, s.t_stop))
        assert seen == collections.Counter({(e, t): 1 for e, n in enumerate(counts) for t in range(n)})
    a, b = (plan_slot(counts, batch_size=2, rank=0, world_size=2, epoch=e, seed=1) for e in (0, 1))
    assert a == plan_slot(counts, batch_size=2, rank=0, world_size=2, epoch=0, seed=1)  # deterministic
    assert a.segments != b.segments  # and reshuffled per epoch
    with pytest.raises(ValueError, match="batch_size >= 2"):
        plan_slot([3], batch_size=1, world_size=2)


def test_image_windows_exactly_once_over_simulated_ranks_and_workers(dataset):
    ds = image_windows(dataset)
    for world_size, workers in ((1, 1), (2, 2), (3, 1)):
        seen, per_rank, _ = slot_ids(ds, world_size, workers)
        assert set(seen.values()) == {1} and set(seen) == all_windows(ds)
        assert per_rank == [len(ds)] * world_size
    ds.rank, ds.world_size = 0, 1
    orders = []
    for epoch in (0, 0, 1):
        ds.set_epoch(epoch)
        orders.append([(b["episode"].tolist(), b["t"].tolist()) for b in ds])
    assert orders[0] == orders[1] and orders[0] != orders[2]


def test_loader_worker_split_with_real_workers(dataset):
    ds = image_windows(dataset, batch_size=4)
    loader = WindowLoader(ds, num_workers=2)
    batches = list(loader)
    ids = [(e, t) for b in batches for e, t in zip(b["episode"].tolist(), b["t"].tolist())]
    assert len(batches) == len(loader) and sorted(ids) == sorted(all_windows(ds))
    assert "_stats" not in batches[0] and loader.stats.windows == len(ids) and not loader.stats.corrupt


# ---- reader: corruption ------------------------------------------------------------------------------


def rewrite_shard(path: Path, change) -> None:
    """Rewrite a tar, passing each member's (name, bytes) through ``change``."""
    with tarfile.open(path) as tar:
        members = [(m, tar.extractfile(m).read()) for m in tar.getmembers()]
    with tarfile.open(path, "w") as tar:
        for m, data in members:
            data = change(m.name, data)
            m.size = len(data)
            tar.addfile(m, io.BytesIO(data))


def test_corrupt_sample_and_truncated_shard_errors_name_file_and_key(copy):
    sources = episode_sources(copy)
    rewrite_shard(sources[0].path, lambda n, d: b"not a jpeg" if n == "ep000000_000005.head_back.jpg" else d)
    with pytest.raises(CorruptSampleError) as e:
        list(iter_step_chunks(sources[0], NECK))
    assert str(sources[0].path) in str(e.value) and "'ep000000_000005'" in str(e.value) and "head_back" in str(e.value)
    rewrite_shard(sources[1].path, lambda n, d: b"{oops" if n == "ep000001_000002.meta.json" else d)
    with pytest.raises(CorruptSampleError, match="ep000001_000002"):
        list(iter_step_chunks(sources[1], NECK, decode=lambda i: False))
    data = sources[2].path.read_bytes()
    sources[2].path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CorruptShardError) as e:
        list(iter_step_chunks(sources[2], NECK))
    assert str(sources[2].path) in str(e.value) and "after sample 'ep000002_" in str(e.value)
    with pytest.raises(CorruptSampleError, match="ep000000_000005"):
        list(image_windows(copy))
    report = validate_dataset(copy)
    assert not report.ok
    found = {(Path(p.file).name, p.key) for p in report.problems}
    assert ("ep000000.tar", "ep000000_000005") in found and ("ep000001.tar", "ep000001_000002") in found
    assert any(name == "ep000002.tar" for name, _ in found)


def test_skip_corrupt_drops_dependent_windows_and_counts_once_over_slots(copy, caplog):
    sources = episode_sources(copy)
    rewrite_shard(sources[0].path, lambda n, d: b"not a jpeg" if n == "ep000000_000005.head_back.jpg" else d)
    data = sources[2].path.read_bytes()
    sources[2].path.write_bytes(data[: len(data) // 2])
    readable = sum(int(c.meta_ok.sum()) for c in iter_step_chunks(sources[2], NECK, skip_corrupt=True))
    ds = image_windows(copy, skip_corrupt=True)
    L2 = LENGTHS[2]
    lost = {(2, t) for t in range(SPEC.n_windows(L2)) if t + SPEC.T_p - 1 >= readable or t >= readable}
    expected = all_windows(ds) - {(0, 5), (0, 6)} - lost  # the bad image is an observation of t = 5, 6
    for world_size, workers in ((1, 1), (2, 2)):
        seen, per_rank, stats = slot_ids(ds, world_size, workers)
        total = {
            k: sum(s[k] for s in stats)
            for k in ("corrupt_samples", "corrupt_shards", "missing_steps", "dropped_windows", "repeated_windows")
        }
        assert total["corrupt_samples"] == 1 and total["corrupt_shards"] == 1
        assert total["missing_steps"] == L2 - readable and total["dropped_windows"] == 2 + len(lost)
        assert set(seen) == expected
        if world_size == 1:
            assert set(seen.values()) == {1} and total["repeated_windows"] == 0
        else:  # DDP keeps the batch count by repeating a few windows of the same slot
            assert per_rank == [len(ds)] * world_size
            assert sum(seen.values()) - len(expected) == total["repeated_windows"] == 2 + len(lost)
    ds.rank, ds.world_size = 0, 1
    with caplog.at_level(logging.WARNING):
        loader = WindowLoader(ds, num_workers=0)
        list(loader)
    assert loader.stats.corrupt_samples == 1 and loader.stats.corrupt_shards == 1
    assert "ep000000_000005" in loader.stats.examples[0] or "ep000000_000005" in " ".join(loader.stats.examples)
    assert "corrupt sample" in caplog.text


# ---- statistics --------------------------------------------------------------------------------------


def test_statistics_train_split_min_max_and_fk_pose(dataset, robot):
    cams = [*NECK]
    stats = compute_statistics(dataset, robot, cams)
    manifest = read_manifest(dataset)
    train = [e for e in manifest["episodes"] if e["split"] == "train"]
    assert len(train) == 3
    assert np.allclose(stats.joints.min, np.min([e["joints_min"] for e in train], 0))
    assert np.allclose(stats.action.max, np.max([e["action_max"] for e in train], 0))
    q = np.concatenate([np.asarray(json.loads((dataset / f"{e['id']}.json").read_text())["joints"]) for e in train])
    poses = CameraKinematics(robot, cams)(torch.from_numpy(q)).reshape(-1, 9).numpy()
    assert np.allclose(stats.pose.min, poses.min(0)) and np.allclose(stats.pose.max, poses.max(0))
    assert len(stats.pose.min) == 9 and len(stats.joints.min) == robot.n_joints
    static = compute_statistics(dataset, robot, ["head_front", "top_down"])  # a static camera is included
    assert static.pose.max[2] == pytest.approx(1.10)  # the top-down camera's height
    plain = stats.to_dict()  # what checkpoints store: plain lists, the layout older files have
    assert plain["pose"]["min"] == list(stats.pose.min) and NormalizerStats.from_dict(plain) == stats
    assert NormalizerStats.coerce(plain) == stats and NormalizerStats.coerce(stats) is stats


def test_normaliser_statistics_refuse_a_bad_layout():
    good = {"joints": {"min": [0.0], "max": [1.0]}, "action": {"min": [0.0], "max": [1.0]}}
    with pytest.raises(ValueError, match=r"need exactly \['joints', 'action', 'pose'\].*got \['action', 'joints'\]"):
        NormalizerStats.from_dict(good)
    with pytest.raises(ValueError, match=r"min <= max, got min=\[2.0\] max=\[1.0\]"):
        NormalizerStats.from_dict(good | {"pose": {"min": [2.0], "max": [1.0]}})
    with pytest.raises(ValueError, match="stats\\['pose'\\] must be a mapping with exactly 'min' and 'max'"):
        NormalizerStats.from_dict(good | {"pose": {"lo": [0.0]}})


# ---- feature cache -----------------------------------------------------------------------------------


class TinyEncoder(torch.nn.Module):
    """Stand-in for a VisionEncoder (contracts.md): centre crop, resize, normalise, linear."""

    def __init__(self, size: int = 8, dim: int = 5, tag: str = "a") -> None:
        super().__init__()
        self.spec = SimpleNamespace(
            input_size=size, mean=(0.5,) * 3, std=(0.25,) * 3, colour_order="RGB", feature_dim=dim
        )
        self.proj = torch.nn.Linear(3 * size * size, dim)
        self.tag = tag

    def resize(self, images: torch.Tensor) -> torch.Tensor:
        x = images.permute(0, 3, 1, 2).float() / 255  # (N, 3, H, W)
        s = min(x.shape[-2:])
        top, left = (x.shape[-2] - s) // 2, (x.shape[-1] - s) // 2
        x = x[..., top : top + s, left : left + s]
        return F.interpolate(x, size=(self.spec.input_size,) * 2, mode="bilinear", antialias=True, align_corners=False)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        mean, std = torch.tensor(self.spec.mean)[:, None, None], torch.tensor(self.spec.std)[:, None, None]
        return (x - mean) / std

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        return self.proj(pixels.flatten(1))

    def identity(self) -> dict:
        return {"name": "tiny-test", "tag": self.tag, "input_size": self.spec.input_size}


def tiny_encoder(seed: int = 0) -> torch.nn.Module:
    """The registered ``tiny-cnn`` (random init, so the seed is its identity), else the stand-in above."""
    torch.manual_seed(seed)
    try:
        from panoptes.config import EncoderConfig
        from panoptes.encoders import build_encoder
    except ImportError:
        return TinyEncoder(tag=str(seed)).eval()
    return build_encoder(EncoderConfig(name="tiny-cnn", weights="random", input_size=16))


def test_feature_cache_built_reused_and_invalidated(copy, robot, tmp_path):
    settings = CacheSettings(cameras=tuple(NECK))
    enc = tiny_encoder()
    cache_dir = tmp_path / "cache"
    first = build_feature_cache(copy, enc, settings, cache_dir=cache_dir)
    assert first.built == ["ep000000", "ep000001", "ep000002", "ep000003"] and first.reused == []
    feats = first.episodes[1].load("features", mmap=True)
    F_ = enc.spec.feature_dim
    assert isinstance(feats, np.memmap) and feats.shape == (LENGTHS[1], len(NECK), 1, F_) and feats.dtype == np.float16
    truth = steps_of(copy, 1)
    with torch.no_grad():
        x = torch.from_numpy(truth["images"].reshape(-1, 32, 32, 3))
        want = enc(enc.normalize(enc.resize(x))).reshape(LENGTHS[1], len(NECK), F_).numpy()
    assert np.allclose(feats[:, :, 0], want, atol=2e-3, rtol=2e-3)
    assert np.allclose(first.episodes[1].load("joints"), truth["joints"])

    again = build_feature_cache(copy, enc, settings, cache_dir=cache_dir)
    assert again.built == [] and len(again.reused) == 4 and again.path == first.path

    other = build_feature_cache(copy, tiny_encoder(seed=1), settings, cache_dir=cache_dir)  # encoder identity changed
    assert other.path != first.path and len(other.built) == 4
    bf16 = build_feature_cache(copy, enc, dataclasses.replace(settings, precision="bf16"), cache_dir=cache_dir)
    assert bf16.path not in (first.path, other.path)

    shard = copy / "ep000002.tar"  # data changed: one shard rewritten, one episode appended
    os.utime(shard, ns=(shard.stat().st_atime_ns, shard.stat().st_mtime_ns + 10**9))
    write_synthetic_dataset(copy, robot, 1, 6, 32, cameras=NECK, seed=9, val_every=4)
    changed = build_feature_cache(copy, enc, settings, cache_dir=cache_dir)
    assert changed.path == first.path and changed.built == ["ep000002", "ep000004"]
    assert sorted(changed.reused) == ["ep000000", "ep000001", "ep000003"] and len(changed.removed) == 1
    assert sorted(p.name.split("-")[0] for p in changed.path.iterdir() if p.is_dir()) == [
        f"ep00000{i}" for i in range(5)
    ]


def test_feature_cache_jitter_variants_and_windows(dataset, tmp_path):
    def jitter(x: torch.Tensor, g: torch.Generator) -> torch.Tensor:
        return (x * (0.5 + torch.rand(x.shape[0], 1, 1, 1, generator=g))).clamp(0, 1)

    settings = CacheSettings(cameras=tuple(NECK), jitter_variants=2, jitter_id="test-jitter")
    enc = tiny_encoder()
    cache = build_feature_cache(dataset, enc, settings, cache_dir=tmp_path, jitter=jitter)
    assert [e.n_variants for e in cache.episodes] == [3, 3, 3, 1]  # train episodes carry 2 jittered copies
    f = cache.episodes[0].load("features")
    assert not np.allclose(f[:, :, 0], f[:, :, 1])
    train = [e for e in cache.episodes[:3]]
    ds = FeatureWindows(episodes=train, spec=SPEC, batch_size=4, shuffle=True, seed=0, use_variants=True)
    seen, per_rank, _ = slot_ids(ds, 2, 2)
    assert set(seen.values()) == {1} and set(seen) == all_windows(ds) and per_rank == [len(ds)] * 2
    ds.rank, ds.world_size = 0, 1
    batch = next(iter(ds))
    assert batch["features"].shape == (4, 2, len(NECK), enc.spec.feature_dim)
    assert batch["features"].dtype == torch.float32
    e, t = batch["episode"][0].item(), batch["t"][0].item()
    obs = SPEC.obs_steps(t, train[e].length)
    cands = train[e].load("features")[obs][:, :, 1:]  # (T_o, N, 2, F): every pick is one of the jittered copies
    got = batch["features"][0].numpy()[:, :, None]
    assert np.isclose(cands, got, atol=1e-3).all(-1).any(-1).all()


# ---- datamodule --------------------------------------------------------------------------------------


def experiment(root: Path, variant: str = "neck", **data) -> ExperimentConfig:
    return ExperimentConfig(
        name="data-test",
        observation=ObservationConfig(variant=variant),
        policy=PolicyConfig(T_o=2, T_p=4, T_a=2),
        data=DataConfig(**{"path": str(root), "batch_size": 4, "num_workers": 0, "shuffle_buffer": 8, **data}),
        train=TrainConfig(seed=1),
    )


def test_datamodule_image_batches_follow_the_contract(dataset, robot):
    dm = DemoDataModule(experiment(dataset), robot)
    dm.setup("fit")
    assert dm.camera_names == NECK and dm.image_hw == (32, 32) and dm.spec.pad_after == 1
    assert dm.stats == compute_statistics(dataset, robot, NECK)
    train = list(dm.train_dataloader())
    b = train[0]
    assert b["images"].shape == (4, 2, 4, 32, 32, 3) and b["images"].dtype == torch.uint8
    assert b["camera_valid"].shape == (4, 2, 4) and b["camera_valid"].dtype == torch.bool
    assert b["joints"].shape == (4, 2, robot.n_joints) and b["joints"].dtype == torch.float32
    assert b["action"].shape == (4, 4, robot.n_joints) and b["action"].dtype == torch.float32
    assert not b["camera_valid"].all()  # dropout=0.1 in the synthetic data
    n_train = sum(SPEC.n_windows(L) for L in LENGTHS[:3])
    assert sum(len(x["t"]) for x in train) == n_train and len(train) == -(-n_train // 4)
    val = list(dm.val_dataloader())
    assert sum(len(x["t"]) for x in val) == SPEC.n_windows(LENGTHS[3]) and dm.episode_ids("val") == ["ep000003"]


def test_datamodule_feature_batches(dataset, robot, tmp_path):
    from panoptes.policy.augment import CacheJitter

    enc = tiny_encoder()
    cfg = experiment(dataset, feature_cache=True, cache_dir=str(tmp_path), feature_jitter_variants=1)
    with pytest.raises(ValueError, match="pass jitter= to DemoDataModule"):  # data never imports the policy
        DemoDataModule(cfg, robot, encoder=enc).prepare_data()
    with pytest.raises(ValueError, match="pass encoder= to DemoDataModule"):
        DemoDataModule(cfg, robot, jitter=CacheJitter(cfg.jitter)).prepare_data()
    dm = DemoDataModule(cfg, robot, encoder=enc, jitter=CacheJitter(cfg.jitter))
    dm.prepare_data()
    dm.setup("fit")
    assert len(dm.feature_cache.built) == 4 and "colour_jitter" in dm.feature_cache.payload["jitter"]
    b = next(iter(dm.train_dataloader()))
    assert set(b) == {"features", "camera_valid", "joints", "action", "episode", "t"}
    assert b["features"].shape == (4, 2, 4, enc.spec.feature_dim) and b["features"].dtype == torch.float32
    again = DemoDataModule(cfg, robot, encoder=enc, jitter=CacheJitter(cfg.jitter))
    again.setup("fit")  # no prepare_data: setup alone reuses the cache
    assert again.feature_cache.built == [] and len(again.feature_cache.reused) == 4


def test_datamodule_rejects_other_robot_and_unrecorded_cameras(dataset, robot):
    other = dataclasses.replace(robot, tip_offset=0.05)
    with pytest.raises(ValueError) as e:
        DemoDataModule(experiment(dataset), other).setup()
    assert robot.description_id in str(e.value) and other.description_id in str(e.value)
    with pytest.raises(ValueError) as e:
        DemoDataModule(experiment(dataset, variant="head"), robot).setup()
    assert "'head_tip'" in str(e.value) and "head_front" in str(e.value) and "'neck'" in str(e.value)


def test_datamodule_in_a_trainer_reshuffles_per_epoch(dataset, robot):
    import lightning.pytorch as pl

    class Probe(pl.LightningModule):
        def __init__(self) -> None:
            super().__init__()
            self.w = torch.nn.Parameter(torch.zeros(1))
            self.orders: dict[int, list] = collections.defaultdict(list)

        def training_step(self, batch, i):
            assert batch["images"].dtype == torch.uint8 and "_stats" not in batch
            self.orders[self.current_epoch] += list(zip(batch["episode"].tolist(), batch["t"].tolist()))
            return (self.w * batch["action"].mean()).sum()

        def configure_optimizers(self):
            return torch.optim.SGD(self.parameters(), lr=0.0)

    dm = DemoDataModule(experiment(dataset, num_workers=1), robot)
    probe = Probe()
    pl.Trainer(
        max_epochs=2,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        accelerator="cpu",
        limit_val_batches=0,
    ).fit(probe, datamodule=dm)
    a, b = probe.orders[0], probe.orders[1]
    assert sorted(a) == sorted(b) and len(set(a)) == len(a) == sum(SPEC.n_windows(L) for L in LENGTHS[:3]) and a != b
