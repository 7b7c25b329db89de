"""The report's statistics on small constructed results: intervals that cover, paired differences that
are exactly computable, and the Markdown table built from a real MLflow store."""

import numpy as np
import pytest

from panoptes.report.bootstrap import bootstrap_ci, paired_difference_runs
from panoptes.report.render import write_report
from panoptes.sim.evaluate import log_to_mlflow


def test_the_two_level_interval_covers_the_true_mean_at_the_protocols_size():
    # 3 training seeds (each its own mean) x 10 episodes, 200 repetitions: the 95 % interval should
    # hold the true mean (0.5) in roughly 95 % of them; with 3 seeds a percentile bootstrap runs a
    # little short, so ask for 85 %.
    rng = np.random.default_rng(1)
    hits = 0
    for k in range(200):
        runs = [rng.normal(0.5 + rng.normal(0, 0.1), 0.2, 10) for _ in range(3)]
        iv = bootstrap_ci(runs, n_boot=1000, seed=k)
        hits += iv.low <= 0.5 <= iv.high
    assert 0.85 <= hits / 200 < 1.0


def test_paired_difference_is_exact_on_constructed_runs_and_pairing_removes_scene_variance():
    seeds = range(100, 110)
    scene = {s: 0.1 * (s - 100) for s in seeds}  # scenes differ a lot: 0.0 ... 0.9
    base = [{s: scene[s] for s in seeds} for _ in range(3)]
    better = [{s: scene[s] + 0.25 for s in seeds} for _ in range(3)]
    d = paired_difference_runs(better, base, n_boot=2000)
    assert d.mean == pytest.approx(0.25) and d.low == pytest.approx(0.25) and d.high == pytest.approx(0.25)
    assert d.n_runs == 3 and d.n_episodes == 10
    # unpaired, the same cells' intervals overlap widely: the scene spread swamps the 0.25
    a, b = bootstrap_ci([list(r.values()) for r in better]), bootstrap_ci([list(r.values()) for r in base])
    assert a.low < b.high

    # training seeds that disagree widen the interval; the point estimate stays the difference of means
    spread = [{s: scene[s] + off for s in seeds} for off in (0.05, 0.25, 0.45)]
    d = paired_difference_runs(spread, base, n_boot=2000)
    assert d.mean == pytest.approx(0.25) and d.low < 0.2 and d.high > 0.3
    assert d.low >= 0.05 - 1e-9 and d.high <= 0.45 + 1e-9


def test_paired_difference_uses_only_the_seeds_every_run_has():
    base = [{0: 0.0, 1: 0.0, 2: 1.0}, {0: 0.0, 1: 0.0}]
    variant = [{0: 1.0, 1: 0.5, 2: 0.0, 3: 1.0}]
    d = paired_difference_runs(variant, base, n_boot=500)
    assert d.n_episodes == 2 and d.mean == pytest.approx(0.75)  # seeds 0 and 1 only
    assert paired_difference_runs([{7: 1.0}], base) is None and paired_difference_runs([], base) is None


def test_paired_difference_interval_covers_the_true_difference():
    rng = np.random.default_rng(2)
    hits = 0
    for k in range(150):
        scene = rng.uniform(0, 1, 10)  # shared by both sides: the pairing
        base = [dict(enumerate(scene + rng.normal(0, 0.05) + rng.normal(0, 0.1, 10))) for _ in range(3)]
        var = [dict(enumerate(scene + 0.2 + rng.normal(0, 0.05) + rng.normal(0, 0.1, 10))) for _ in range(3)]
        d = paired_difference_runs(var, base, n_boot=1000, seed=k)
        hits += d.low <= 0.2 <= d.high
    assert 0.85 <= hits / 150 < 1.0


def _training_run(uri, steps, minutes):
    import mlflow

    client = mlflow.MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name("train-test") or client.get_experiment(client.create_experiment("train-test"))
    run = client.create_run(exp.experiment_id)
    client.log_metric(run.info.run_id, "train/steps", steps)
    client.log_metric(run.info.run_id, "train/minutes", minutes)
    return run.info.run_id


def _log(uri, variant, scenario, scores, train_seed=None, train_run=None):
    tags = {} if train_seed is None else {"panoptes.train_seed": str(train_seed)}
    if train_run is not None:
        tags["panoptes.train_run"] = train_run
    result = {"task": "sweep", "scenario": scenario, "variant": variant, "policy": variant, "blink_mode": "mask",
              "score_mean": float(np.mean(scores)), "score_std": float(np.std(scores)), "success_rate": 0.0,
              "episodes": [{"score": s} for s in scores],
              "config": {"episodes": len(scores), "seed": 100_000, "width": 32, "height": 32, "tags": tags}}  # fmt: skip
    log_to_mlflow(result, uri, "eval-test")


def test_markdown_report_gives_intervals_paired_differences_n_and_compute(tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    for ref, s in (("expert", 1.0), ("do-nothing", 0.0)):
        _log(uri, ref, "nominal", [s] * 4)
    for seed in range(2):
        _log(uri, "whole_body", "nominal", [0.5, 0.75, 1.0, 0.25], seed, _training_run(uri, 2400, 12.0 + seed))
        _log(uri, "head", "nominal", [0.25, 0.5, 0.75, 0.0], seed, _training_run(uri, 2400, 5.0))
    _log(uri, "head", "nominal", [1.0, 1.0, 1.0, 1.0], 1, _training_run(uri, 2400, 5.0))  # newer: replaces seed 1's
    md = write_report(uri, "eval-test", tmp_path / "report")["markdown"].read_text()
    assert "| expert (upper bound) | 100.0 [100.0, 100.0] (n=1×4) | – |" in md
    assert "| do-nothing (lower bound) | 0.0 [0.0, 0.0] (n=1×4) | – |" in md
    wb = next(ln for ln in md.splitlines() if ln.startswith("| whole_body |"))
    assert wb.startswith("| whole_body | 62.5 [") and "(n=2×4)" in wb and "2400 steps, 12.0–13.0 min" in wb
    head = next(ln for ln in md.splitlines() if ln.startswith("| head | ") and "[" in ln and "steps" in ln)
    assert head.startswith("| head | 68.8 [")  # (0.375 + 1.0) / 2: seed 1's newer run counts, once
    diff = next(ln for ln in md.splitlines() if ln.startswith("| head | +"))
    assert diff.startswith("| head | +6.2 [") and "(2 vs 2 runs, 4 seeds)" in diff
