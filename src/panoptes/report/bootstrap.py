"""Confidence intervals for closed-loop scores: a two-level bootstrap over seeds and episodes.

A results cell holds several evaluation runs (one per training seed, or pooled reference runs), each
with its episodes. Its score is the mean of the run means. The interval resamples the runs with
replacement, then the episodes inside each drawn run, and takes the percentile interval of the
resampled score (Davison & Hinkley's two-stage bootstrap). With one run it is the plain bootstrap over
episodes; with one episode per run, over seeds.

``paired_difference_runs`` (what the reports use) compares a variant with a baseline (whole_body)
on the same evaluation episodes (the same episode seed starts the same scene): the episode seeds are
drawn once for both sides, the training seeds of each side independently. ``paired_difference`` is
the one-level form: per-seed differences of the two means, bootstrapped over the seeds both have.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, kw_only=True)
class Interval:
    mean: float
    low: float
    high: float
    n_runs: int
    n_episodes: int
    level: float = 0.95


def bootstrap_ci(
    runs: Sequence[Sequence[float]], *, level: float = 0.95, n_boot: int = 4000, seed: int = 0
) -> Interval:
    """``runs``: the episode scores of each run. -> mean of run means and its percentile interval."""
    runs = [np.asarray(r, float) for r in runs if len(r)]
    if not runs:
        raise ValueError("bootstrap_ci needs at least one run with at least one episode")
    if not 0 < level < 1:
        raise ValueError(f"level must be in (0, 1), got {level}")
    rng = np.random.default_rng(seed)
    n_runs = len(runs)
    run_pick = rng.integers(0, n_runs, size=(n_boot, n_runs))  # (B, R): which run fills each slot
    means = np.empty((n_boot, n_runs))
    for k, r in enumerate(runs):  # for every run, n_boot resampled episode means
        episodes = rng.integers(0, len(r), size=(n_boot, len(r)))
        means[:, k] = r[episodes].mean(axis=1)
    stat = np.take_along_axis(means, run_pick, axis=1).mean(axis=1)  # (B,)
    alpha = (1.0 - level) / 2
    low, high = np.quantile(stat, [alpha, 1.0 - alpha])
    return Interval(mean=float(np.mean([r.mean() for r in runs])), low=float(low), high=float(high), n_runs=n_runs,
                    n_episodes=int(sum(len(r) for r in runs)), level=level)  # fmt: skip


def paired_difference(
    variant: Mapping[int, Sequence[float]],
    baseline: Mapping[int, Sequence[float]],
    *,
    level: float = 0.95,
    n_boot: int = 4000,
    seed: int = 0,
) -> Interval | None:
    """Episode seed -> scores (one per training seed) for each side; None when they share no seed."""
    common = sorted(set(variant) & set(baseline))
    if not common:
        return None
    diffs = [[float(np.mean(variant[s]) - np.mean(baseline[s]))] for s in common]
    iv = bootstrap_ci([[d[0] for d in diffs]], level=level, n_boot=n_boot, seed=seed)
    return Interval(mean=iv.mean, low=iv.low, high=iv.high, n_runs=len(common), n_episodes=len(common), level=level)


def paired_difference_runs(
    variant: Sequence[Mapping[int, float]],
    baseline: Sequence[Mapping[int, float]],
    *,
    level: float = 0.95,
    n_boot: int = 4000,
    seed: int = 0,
) -> Interval | None:
    """The difference of two cells' scores, paired on evaluation seed, with a two-level interval.

    Each side is its runs (one per training seed), each run ``episode seed -> score``. Only the episode
    seeds every run of both sides has count. The statistic is mean(variant) - mean(baseline) over those
    seeds. A bootstrap replicate draws the episode seeds once, with replacement, for both sides (the
    pairing: the same scenes), and each side's training seeds independently (they are different
    training runs). -> None when the sides share no episode seed."""
    runs = [*variant, *baseline]
    if not variant or not baseline:
        return None
    common = sorted(set.intersection(*(set(r) for r in runs)))
    if not common:
        return None
    v = np.array([[r[s] for s in common] for r in variant], float)  # (R_v, S)
    b = np.array([[r[s] for s in common] for r in baseline], float)  # (R_b, S)
    rng = np.random.default_rng(seed)
    episodes = rng.integers(0, len(common), size=(n_boot, len(common)))  # (B, S): shared by both sides

    def side(x: np.ndarray) -> np.ndarray:
        per_run = x[:, episodes].mean(axis=2).T  # (B, R): each run's mean over the drawn episodes
        pick = rng.integers(0, x.shape[0], size=(n_boot, x.shape[0]))
        return np.take_along_axis(per_run, pick, axis=1).mean(axis=1)  # (B,)

    stat = side(v) - side(b)
    alpha = (1.0 - level) / 2
    low, high = np.quantile(stat, [alpha, 1.0 - alpha])
    return Interval(mean=float(v.mean() - b.mean()), low=float(low), high=float(high), n_runs=len(variant),
                    n_episodes=len(common), level=level)  # fmt: skip
