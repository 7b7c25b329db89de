"""The report's statistics on constructed results whose truth is known: intervals that cover at the
protocol's size, the probability of improvement against scipy's Mann-Whitney U, the power calculation
against Cohen's tables and a simulation through the public function, the edge cases, and the Markdown
report built from a real MLflow store."""

import numpy as np
import pytest
from scipy import stats

from panoptes.report.calibration import Setting, coverage
from panoptes.report.render import write_report
from panoptes.report.stats import (
    Method,
    Spread,
    cell_estimate,
    cell_interval,
    detectable_difference,
    paired_difference,
    probability_of_improvement,
)
from panoptes.sim.evaluate import log_to_mlflow

# 3 training seeds x 10 episodes: no seed spread, 0.10, 0.25; episode spread 0.1 and 0.2; scenes
# independent or shared; scores clipped to [0, 1] or Beta-distributed
SETTINGS = [
    Setting(family="clipped-normal", seed=0.0, episode=0.1, scenes="independent"),
    Setting(family="clipped-normal", seed=0.10, episode=0.2, scenes="shared"),
    Setting(family="clipped-normal", seed=0.25, episode=0.1, scenes="independent"),
    Setting(family="beta", seed=0.25, episode=0.2, scenes="shared"),
    Setting(family="beta", seed=0.05, episode=0.1, scenes="shared"),
]


@pytest.mark.parametrize("setting", SETTINGS, ids=lambda s: f"{s.family}-seed{s.seed}-ep{s.episode}-{s.scenes}")
def test_cell_paired_and_improvement_intervals_cover_95_percent_at_three_seeds(setting):
    # 2000 constructed matrices: the coverage's own standard error is 0.005, so the band is ±4 of them
    result = coverage(setting, trials=2000, seed=7)
    assert 0.93 <= result["coverage"]["cell"] <= 0.97, result
    assert 0.93 <= result["coverage"]["difference"] <= 0.97, result
    assert 0.93 <= result["coverage"]["improvement"] <= 0.97, result


def test_the_public_interval_is_the_batched_one():
    rng = np.random.default_rng(3)
    x = rng.uniform(0, 1, (3, 10))
    iv = cell_interval([dict(enumerate(row)) for row in x])
    low, high = cell_estimate(x[None]).bounds(0.95, (0.0, 1.0))
    assert iv.method is Method.CROSSED and (iv.n_runs, iv.n_episodes) == (3, 10)
    assert iv.mean == pytest.approx(x.mean()) and (iv.low, iv.high) == pytest.approx((low[0], high[0]))
    # the floor: never narrower than the t interval over the three seed means
    seed_means = x.mean(axis=1)
    floor = stats.t.ppf(0.975, 2) * seed_means.std(ddof=1) / np.sqrt(3)
    assert iv.high - iv.low >= 2 * floor - 1e-12 or iv.high == 1.0 or iv.low == 0.0


def test_probability_of_improvement_is_mann_whitney_per_episode_seed_with_ties_half():
    rng = np.random.default_rng(4)
    a = rng.integers(0, 4, (3, 8)) / 4  # coarse scores: many ties
    b = rng.integers(0, 4, (3, 8)) / 4
    p = probability_of_improvement([dict(enumerate(r)) for r in a], [dict(enumerate(r)) for r in b])
    per_seed = [stats.mannwhitneyu(a[:, j], b[:, j], alternative="greater").statistic / 9 for j in range(8)]
    assert p.mean == pytest.approx(np.mean(per_seed)) and p.low <= p.mean <= p.high
    always = probability_of_improvement([{0: 1.0, 1: 0.9}] * 2, [{0: 0.2, 1: 0.1, 2: 0.5}] * 2)
    assert always.mean == 1.0 and always.n_episodes == 2  # seed 2 is not shared
    assert always.high == 1.0 and 0.0 < always.low < 0.9  # no spread seen, yet two runs a side prove little
    assert probability_of_improvement([{0: 0.5}], [{0: 0.5}]).mean == 0.5


def test_power_formula_matches_cohens_two_sample_table():
    # two-sample t test, alpha 0.05 two-sided, power 0.8: d = 1 needs 17 per group, d = 0.5 needs 64
    def n_for(d):
        return next(n for n in range(2, 200) if detectable_difference(np.sqrt(2 / n), 2 * n - 2) <= d)

    assert n_for(1.0) == 17 and n_for(0.5) == 64
    assert detectable_difference(0.1, 1e9) == pytest.approx((stats.norm.ppf(0.975) + stats.norm.ppf(0.8)) * 0.1, 1e-3)


def test_the_detectable_difference_is_found_80_percent_of_the_time_by_the_report():
    spread = Spread(seed_a=0.1, seed_b=0.1, scene=0.05, episode_a=0.15, episode_b=0.15)
    gap = spread.detectable(3, 10)
    assert 0.2 < gap < 0.6
    rng = np.random.default_rng(11)
    found = 0
    for _ in range(600):  # fresh matrices through the report's own function
        scene = rng.normal(0, 0.05, 10)
        var = [dict(enumerate(gap + rng.normal(0, 0.1) + scene + rng.normal(0, 0.15, 10))) for _ in range(3)]
        base = [dict(enumerate(rng.normal(0, 0.1) + rng.normal(0, 0.15, 10))) for _ in range(3)]
        d = paired_difference(var, base)
        found += d.low > 0 or d.high < 0
    assert 0.75 <= found / 600 <= 0.85
    assert spread.seeds_needed(gap, 10) == 3 and spread.seeds_needed(gap / 3, 10) > 10


def test_edge_cases_say_what_they_measured():
    one = cell_interval([{100: 0.2, 101: 0.4, 102: 0.9}])
    assert one.method is Method.EPISODES and one.n_runs == 1 and one.df == 2
    assert one.low < one.mean < one.high
    flat = cell_interval([{0: 0.5, 1: 0.5}, {0: 0.5, 1: 0.5}, {0: 0.5, 1: 0.5}])
    assert flat.method is Method.EXACT and flat.low == flat.mean == flat.high == 0.5
    pooled = cell_interval([{100000: 0.7, 100001: 0.8}, {100003: 0.9}], pooled=True)
    assert pooled.method is Method.EPISODES and pooled.n_episodes == 3 and pooled.mean == pytest.approx(0.8)
    apart = cell_interval([{0: 0.1, 1: 0.2}, {5: 0.8, 6: 0.9}])  # no shared scenes: the run means
    assert apart.method is Method.RUN_MEANS and apart.mean == pytest.approx(0.5) and apart.high - apart.low > 0.5
    single = cell_interval([{0: 0.3}])
    assert single.method is Method.NONE and np.isnan(single.low)
    with pytest.raises(ValueError, match="at least one run"):
        cell_interval([{}])
    # seeds that disagree widen the interval however many episodes each has
    wide = cell_interval([dict.fromkeys(range(100), v) for v in (0.0, 1.0, 0.0, 1.0)])
    assert wide.mean == 0.5 and wide.high - wide.low > 0.4


def test_paired_difference_is_exact_on_constructed_runs_and_pairing_removes_scene_variance():
    seeds = range(100, 110)
    scene = {s: 0.1 * (s - 100) for s in seeds}  # scenes differ a lot: 0.0 ... 0.9
    base = [{s: scene[s] for s in seeds} for _ in range(3)]
    better = [{s: scene[s] + 0.05 for s in seeds} for _ in range(3)]
    d = paired_difference(better, base)
    assert d.mean == pytest.approx(0.05) and d.low == pytest.approx(0.05) and d.high == pytest.approx(0.05)
    assert d.n_runs == 3 and d.n_episodes == 10
    a, b = cell_interval(better), cell_interval(base)  # unpaired, the scene spread swamps the 0.05
    assert a.low < b.high
    spread = [{s: scene[s] + off for s in seeds} for off in (0.0, 0.05, 0.10)]
    d = paired_difference(spread, base)  # training seeds that disagree: a t interval over three of them
    assert d.mean == pytest.approx(0.05) and d.low < 0.0 and d.high > 0.1


def test_paired_difference_uses_only_the_seeds_every_run_has():
    base = [{0: 0.0, 1: 0.0, 2: 1.0}, {0: 0.0, 1: 0.0}]
    variant = [{0: 1.0, 1: 0.5, 2: 0.0, 3: 1.0}]
    d = paired_difference(variant, base)
    assert d.n_episodes == 2 and d.mean == pytest.approx(0.75) and d.method is Method.EPISODES  # seeds 0, 1
    assert paired_difference([{7: 1.0}], base) is None and paired_difference([], base) is None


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


def test_markdown_report_gives_intervals_paired_differences_power_n_and_compute(tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    for ref, s in (("expert", 1.0), ("do-nothing", 0.0)):
        _log(uri, ref, "nominal", [s] * 4)
    wb = {0: [0.5, 0.75, 1.0, 0.25], 1: [0.75, 0.75, 1.0, 0.5]}
    for seed in range(2):
        _log(uri, "whole_body", "nominal", wb[seed], seed, _training_run(uri, 2400, 12.0 + seed))
        _log(uri, "head", "nominal", [0.25, 0.5, 0.75, 0.0], seed, _training_run(uri, 2400, 5.0))
    _log(uri, "head", "nominal", [1.0, 1.0, 1.0, 1.0], 1, _training_run(uri, 2400, 5.0))  # newer: replaces seed 1's
    md = write_report(uri, "eval-test", tmp_path / "report")["markdown"].read_text()
    assert "| expert (upper bound) | 100.0 [100.0, 100.0] (n=1×4; episodes only) | – |" in md
    assert "| do-nothing (lower bound) | 0.0 [0.0, 0.0] (n=1×4; episodes only) | – |" in md
    row = next(ln for ln in md.splitlines() if ln.startswith("| whole_body |"))
    expect = cell_interval([dict(zip(range(100_000, 100_004), wb[s])) for s in range(2)])
    assert row.startswith(f"| whole_body | 68.8 [{100 * expect.low:.1f}, {100 * expect.high:.1f}] (n=2×4) |")
    assert "2400 steps, 12.0–13.0 min" in row
    head = next(ln for ln in md.splitlines() if ln.startswith("| head | ") and "[" in ln and "steps" in ln)
    assert head.startswith("| head | 68.8 [")  # (0.375 + 1.0) / 2: seed 1's newer run counts, once
    diff = next(ln for ln in md.splitlines() if ln.startswith("| head | +") or ln.startswith("| head | -"))
    assert diff.startswith("| head | +0.0 [") and "(2 vs 2 runs, 4 seeds)" in diff
    power = next(ln for ln in md.splitlines() if ln.startswith("| head | nominal |"))
    cells = [c.strip() for c in power.strip("|").split("|")]
    assert cells[2].startswith("0.5") and cells[3] == "> 100 at 2 seeds" and len(cells[4].split(" / ")) == 2
