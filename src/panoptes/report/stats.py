"""Intervals for closed-loop scores at a few training seeds: t intervals over the crossed design.

A results cell is a few training runs (training seeds), each evaluated on the same episode seeds (the
same scenes): a runs × scenes table of scores. Its score is the mean over the table. What varies from
one repetition of the protocol to the next is the training seeds *and* the scenes, so the variance of
that mean has three parts (Cornfield & Tukey's crossed random-effects model):

    var(mean) = σ²_seed / R + σ²_scene / E + σ²_residual / (R·E)

Each part is estimated from the table's mean squares (two-way ANOVA): the seed and residual parts
together are MS_runs/(R·E) with R − 1 df, the t interval over the R seed means (the remedy Colas et
al. 2018 give for few seeds); the scene part is added when the scenes differ significantly (F test at
``SCENE_PRETEST``), with Satterthwaite's df; and the interval is never narrower than the t interval
over the seed means alone. A percentile bootstrap over three training runs is too narrow (its
resampled spread is (R − 1)/R of the real one and it takes a handful of distinct values), which is why
the report no longer uses one; ``python -m panoptes.report.calibration`` measures the coverage.

The same model gives the paired difference of two cells on the same scenes (Welch over the seed
means; the scene main effect cancels, the variant × scene part does not), the probability of
improvement (Agarwal et al. 2021's P(X > Y), here over paired episodes and both sides' training
seeds, with a Wilson-type interval) and the smallest difference the protocol detects (the paired
interval's own rejection rate, simulated at the measured spread; ``detectable_difference`` is the
textbook noncentral t formula).

Cells that are not a crossed table fall back, and their ``Interval.method`` says how: one training run
or a reference row that pools runs without training seeds (``pooled``) use a t interval over the
episodes (training-seed spread not measured); runs that do not share their episode seeds, a t
interval over the run means.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

Runs = Sequence[Mapping[int, float]]  # one training run each: episode seed -> score


class Method(StrEnum):
    """How an interval was computed (the table's shape decides)."""

    CROSSED = "crossed"  # training seeds × shared episode seeds, t with Satterthwaite's df
    RUN_MEANS = "run-means"  # runs on different episode seeds: t over the run means
    EPISODES = "episodes"  # one run, or pooled reference runs: t over episodes, seed spread not measured
    EXACT = "exact"  # no spread at all in the data: the interval is the point
    NONE = "none"  # one score: no interval


@dataclass(frozen=True, kw_only=True)
class Interval:
    mean: float
    low: float
    high: float
    n_runs: int
    n_episodes: int  # per run for a crossed table, else in all
    level: float = 0.95
    df: float = math.nan  # the t interval's degrees of freedom
    se: float = math.nan  # the standard error the interval is built on
    method: Method = Method.CROSSED

    def __post_init__(self) -> None:
        if not 0 < self.level < 1:
            raise ValueError(f"level must be in (0, 1), got {self.level}")
        if self.n_runs < 1 or self.n_episodes < 1:
            raise ValueError(f"an interval needs a run and an episode, got {self.n_runs} runs, {self.n_episodes}")
        if self.method is not Method.NONE and not self.low <= self.mean <= self.high:
            raise ValueError(f"interval [{self.low}, {self.high}] does not hold its mean {self.mean}")


# --- the estimates, vectorised over a leading batch of tables --------------------------------------------

SCENE_PRETEST = 0.10  # the scene term enters when the scenes' spread is significant at this level


@dataclass(frozen=True)
class Estimate:
    """Arrays of one shape: the estimate, its variance and Satterthwaite df, and the floor: the seed
    terms alone (variance, df). The interval is never narrower than the floor's t interval."""

    mean: np.ndarray
    var: np.ndarray
    df: np.ndarray
    floor_var: np.ndarray
    floor_df: np.ndarray

    def bounds(self, level: float, clip: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
        """mean ± max(t_df · √var, t_floor_df · √floor_var), clipped to ``clip``; elementwise."""
        from scipy import stats

        q = 0.5 + level / 2
        with np.errstate(invalid="ignore"):
            half = np.maximum(_t_half(stats, q, self.var, self.df), _t_half(stats, q, self.floor_var, self.floor_df))
        return np.clip(self.mean - half, *clip), np.clip(self.mean + half, *clip)


def _t_half(stats, q: float, var: np.ndarray, df: np.ndarray) -> np.ndarray:
    var, df = np.asarray(var, float), np.asarray(df, float)
    ok = (var > 0) & (df > 0)
    return np.where(ok, stats.t.ppf(q, np.where(ok, np.minimum(df, 1e9), 1.0)) * np.sqrt(np.where(ok, var, 0)), 0.0)


def _satterthwaite(parts: list[tuple[np.ndarray, float]], shape) -> tuple[np.ndarray, np.ndarray]:
    """Σ terms and their Satterthwaite df; ``parts``: (coefficient × mean square, df of that MS)."""
    var = sum((p for p, _ in parts), np.zeros(shape))
    denom = sum((p**2 / d for p, d in parts), np.zeros(shape))
    with np.errstate(divide="ignore", invalid="ignore"):
        return var, np.where(denom > 0, var**2 / np.where(denom > 0, denom, 1.0), np.inf)


def _significant(ms: np.ndarray, noise: np.ndarray, df1: float, df2: float) -> np.ndarray:
    """ms / noise above the F(df1, df2) quantile at SCENE_PRETEST (a zero noise: any positive ms)."""
    from scipy import stats

    crit = stats.f.ppf(1 - SCENE_PRETEST, df1, df2) if df2 > 0 else np.inf
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(noise > 0, ms > crit * noise, ms > 0)


def _two_way(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(..., R, E) -> the mean squares of runs, scenes and residual (each (...))."""
    r, e = x.shape[-2:]
    grand = x.mean(axis=(-2, -1), keepdims=True)
    run = x.mean(axis=-1, keepdims=True)
    scene = x.mean(axis=-2, keepdims=True)
    ms_run = e * ((run - grand) ** 2).sum(axis=(-2, -1)) / max(r - 1, 1)
    ms_scene = r * ((scene - grand) ** 2).sum(axis=(-2, -1)) / max(e - 1, 1)
    ms_res = ((x - run - scene + grand) ** 2).sum(axis=(-2, -1)) / max((r - 1) * (e - 1), 1)
    return ms_run, ms_scene, ms_res


def cell_estimate(x: np.ndarray) -> Estimate:
    """The mean of a runs × scenes table (..., R, E), R >= 2, every run on the same episode seeds.

    var = σ²_seed/R + σ²_res/(R·E) [= MS_run/(R·E), df R − 1] + σ²_scene/E [= (MS_scene − MS_res)/(R·E),
    when the scenes differ significantly], df by Satterthwaite. Floor: the first part alone, which is the
    t interval over the R seed means."""
    x = np.asarray(x, float)
    r, e = x.shape[-2:]
    if r < 2:
        raise ValueError(f"cell_estimate needs >= 2 runs, got {r}")
    n = r * e
    ms_run, ms_scene, ms_res = _two_way(x)
    run = (ms_run / n, r - 1)
    parts = [run]
    if e > 1:
        keep = _significant(ms_scene, ms_res, e - 1, (r - 1) * (e - 1))
        parts += [(np.where(keep, ms_scene / n, 0.0), e - 1), (np.where(keep, -ms_res / n, 0.0), (r - 1) * (e - 1))]
    var, df = _satterthwaite(parts, ms_run.shape)
    return Estimate(x.mean(axis=(-2, -1)), var, df, run[0], np.full(ms_run.shape, r - 1.0))


def difference_estimate(v: np.ndarray, b: np.ndarray) -> Estimate:
    """mean(v) − mean(b) for two tables (..., R_v, E) and (..., R_b, E) on the same episode seeds, whose
    training runs are independent.

    var = Σ_sides MS_run/(R·E) [σ²_seed/R + σ²_res/(R·E), df R − 1: Welch over the seed means]
          + σ²_(v−b)×scene/E [(var_j(d_j) − Σ_sides MS_res/R)/E, when significant]:
    the scenes' common difficulty cancels in the per-scene difference d_j, what the variant does
    differently on a scene does not. A side with one run has no seed term: its spread is in d_j. Floor:
    the Welch part alone."""
    v, b = np.asarray(v, float), np.asarray(b, float)
    e = v.shape[-1]
    d_scene = v.mean(axis=-2) - b.mean(axis=-2)  # (..., E)
    diff = d_scene.mean(axis=-1)
    seeds, residual, res_parts, res_df = [], np.zeros(diff.shape), [], 0
    for side in (v, b):
        r = side.shape[-2]
        if r < 2:
            continue
        ms_run, _, ms_res = _two_way(side)
        seeds.append((ms_run / (r * e), r - 1))
        if e > 1:
            residual = residual + ms_res / r
            res_parts.append((ms_res / (r * e), (r - 1) * (e - 1)))
            res_df += (r - 1) * (e - 1)
    parts = list(seeds)
    if e > 1:
        v_scene = d_scene.var(axis=-1, ddof=1)
        keep = _significant(v_scene, residual, e - 1, res_df) if seeds else np.ones(diff.shape, bool)
        parts.append((np.where(keep, v_scene / e, 0.0), e - 1))
        parts += [(np.where(keep, -p, 0.0), d) for p, d in res_parts]
    var, df = _satterthwaite(parts, diff.shape)
    floor_var, floor_df = _satterthwaite(seeds, diff.shape)
    return Estimate(diff, var, df, floor_var, floor_df)


def improvement_table(better: np.ndarray, other: np.ndarray) -> np.ndarray:
    """(..., R_a, E), (..., R_b, E) -> (..., R_a, R_b, E): 1 where run a beat run b on that episode,
    1/2 on a tie, else 0 (the Mann-Whitney kernel)."""
    a = np.asarray(better, float)[..., :, None, :]
    b = np.asarray(other, float)[..., None, :, :]
    return (a > b) + 0.5 * (a == b)


@dataclass(frozen=True)
class ShareEstimate(Estimate):
    """An estimate of a probability: its interval is Wilson's score form with the effective sample
    size θ̂(1 − θ̂)/var, so it stays inside [0, 1] and does not shrink to a point near 0 or 1."""

    n_max: float = 1.0  # the table's cells: no more information than that
    n_none: float = 1.0  # the effective size where the data show no spread (θ̂ at 0 or 1)

    def bounds(self, level: float, clip: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
        from scipy import stats

        m, var = np.asarray(self.mean, float), np.asarray(self.var, float)
        pq = m * (1 - m)
        spread = (var > 0) & (pq > 0)
        df = np.where(spread, np.minimum(self.df, 1e9), np.maximum(self.floor_df, 1.0))
        t = stats.t.ppf(0.5 + level / 2, df)
        with np.errstate(divide="ignore", invalid="ignore"):
            n = np.clip(np.where(spread, pq / np.where(spread, var, 1.0), self.n_none), 1.0, self.n_max)
        centre = (m + t**2 / (2 * n)) / (1 + t**2 / n)
        half = t / (1 + t**2 / n) * np.sqrt(pq / n + t**2 / (4 * n**2))
        return np.clip(centre - half, *clip), np.clip(centre + half, *clip)


def improvement_estimate(better: np.ndarray, other: np.ndarray) -> ShareEstimate:
    """P(better > other) over the (..., R_a, R_b, E) table of comparisons.

    Its variance is that of the runs' placements (each side's run means of the table, as DeLong's for
    the area under a ROC curve: σ²/R per side), its df Satterthwaite's for the crossed table
    (``crossed_variance``), the interval Wilson's score form. The crossed variance itself, whose
    clipped components add up, ran 1.6 × too large where the seeds agree; the placements' did not."""
    h = improvement_table(better, other)
    mean, crossed, df = crossed_variance(h, 3)
    seeds = []
    for axis in (-3, -2):
        r = h.shape[axis]
        if r > 1:
            means = h.mean(axis=tuple(a for a in (-3, -2, -1) if a != axis))
            seeds.append((means.var(axis=-1, ddof=1) / r, r - 1))
    var = _satterthwaite(seeds, mean.shape)[0] if seeds else crossed  # one run a side: the episodes'
    ra, rb, e = h.shape[-3:]
    none_df = np.full(mean.shape, float(min(ra, rb) - 1 if min(ra, rb) > 1 else max(e - 1, 1)))
    return ShareEstimate(mean, var, df, var, none_df, n_max=float(ra * rb * e), n_none=float(ra * rb))


def crossed_variance(x: np.ndarray, n_factors: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean, variance of the mean and Satterthwaite df of a fully crossed table, one score per cell.

    ``x``: (..., n_1, ..., n_k), the last ``n_factors`` axes the random factors (training runs, episode
    seeds, ...), leading axes a batch. Factors of size 1 contribute nothing that can be estimated (their
    spread is absorbed in the others). Each variance component σ²_S (S a set of factors) comes from the
    mean squares by Möbius inversion of E[MS_S] = Σ_{T ⊇ S} (N / Π_{f∈T} n_f) σ²_T; negative ones
    count as zero; var(mean) = Σ_S σ²_S / Π_{f∈S} n_f."""
    x = np.asarray(x, float)
    first = x.ndim - n_factors
    batch = x.shape[:first]
    axes = [first + k for k, n in enumerate(x.shape[first:]) if n > 1]
    mean = x.mean(axis=tuple(range(first, x.ndim)))
    if not axes:
        return mean, np.zeros(batch), np.full(batch, np.inf)
    n = {a: x.shape[a] for a in axes}
    total = math.prod(n.values())
    subsets = [s for r in range(1, len(axes) + 1) for s in itertools.combinations(axes, r)]
    ms, dfs = {}, {}
    for s in subsets:  # the effect of S: inclusion-exclusion over the marginal means of its subsets
        effect = np.zeros([1] * x.ndim)
        for r in range(len(s) + 1):
            for t in itertools.combinations(s, r):
                others = tuple(a for a in range(first, x.ndim) if a not in t)
                effect = effect + (-1) ** (len(s) - r) * x.mean(axis=others, keepdims=True)
        dfs[s] = math.prod(n[a] - 1 for a in s)
        copies = total / math.prod(n[a] for a in s)  # the cells that share one level of S
        ms[s] = copies * (effect**2).sum(axis=tuple(range(first, x.ndim))) / dfs[s]  # (...)
    coef = {t: np.zeros(batch) for t in subsets}  # of each MS in var(mean), after the clipping
    for s in subsets:
        above = [t for t in subsets if set(s) <= set(t)]
        keep = sum((-1) ** (len(t) - len(s)) * ms[t] for t in above) > 0  # σ²_S > 0
        for t in above:
            coef[t] = coef[t] + np.where(keep, (-1) ** (len(t) - len(s)) / total, 0.0)
    var, df = _satterthwaite([(coef[t] * ms[t], dfs[t]) for t in subsets], batch)
    return mean, var, df


# --- what the report uses -----------------------------------------------------------------------------


def _interval(est: Estimate | None, point: float, *, level, clip, n_runs, n_episodes, method) -> Interval:
    if est is None:  # one score
        return Interval(mean=point, low=math.nan, high=math.nan, n_runs=n_runs, n_episodes=n_episodes, level=level,
                        method=Method.NONE)  # fmt: skip
    low, high = (float(b) for b in est.bounds(level, clip))
    if high - low <= 1e-12:  # no spread in the data (up to rounding)
        method = Method.EXACT
    return Interval(mean=float(est.mean), low=low, high=high, n_runs=n_runs, n_episodes=n_episodes, level=level,
                    df=float(est.df), se=math.sqrt(max(float(est.var), float(est.floor_var), 0.0)),
                    method=method)  # fmt: skip


def _sample(x: np.ndarray) -> Estimate | None:
    """A plain sample's mean and its t interval (n − 1 df); None for one value."""
    if len(x) < 2:
        return None
    var = np.asarray(x.var(ddof=1) / len(x))
    df = np.asarray(len(x) - 1.0)
    return Estimate(np.asarray(x.mean()), var, df, var, df)


def _table(runs: Runs) -> np.ndarray | None:
    """Runs that all have the same episode seeds -> (R, E) scores in seed order, else None."""
    seeds = [set(r) for r in runs]
    if any(s != seeds[0] for s in seeds):
        return None
    order = sorted(seeds[0])
    return np.array([[r[s] for s in order] for r in runs], float)


def _clip(values) -> tuple[float, float]:
    return (0.0, 1.0) if all(0 <= v <= 1 for v in values) else (-math.inf, math.inf)


def cell_interval(runs: Runs, *, level: float = 0.95, pooled: bool = False) -> Interval:
    """A cell's score (mean over its runs and episodes) with its t interval (``cell_estimate``).

    ``runs``: each run's episode seed -> score. ``pooled``: the runs are repeated evaluations of one
    fixed policy (a reference row), not training seeds: all their episodes are one sample."""
    runs = [r for r in runs if len(r)]
    if not runs:
        raise ValueError("cell_interval needs at least one run with at least one episode")
    if not 0 < level < 1:
        raise ValueError(f"level must be in (0, 1), got {level}")
    flat = np.array([s for r in runs for s in r.values()], float)
    clip = _clip(flat)
    if pooled or len(runs) == 1:
        return _interval(_sample(flat), float(flat.mean()), level=level, clip=clip, n_runs=len(runs),
                         n_episodes=len(flat), method=Method.EPISODES)  # fmt: skip
    x = _table(runs)
    if x is None or x.shape[1] == 1:  # no shared scenes to cross: the run means are the sample
        means = np.array([np.mean(list(r.values())) for r in runs])
        return _interval(_sample(means), float(means.mean()), level=level, clip=clip, n_runs=len(runs),
                         n_episodes=len(flat), method=Method.RUN_MEANS)  # fmt: skip
    return _interval(cell_estimate(x), float(x.mean()), level=level, clip=clip, n_runs=x.shape[0],
                     n_episodes=x.shape[1], method=Method.CROSSED)  # fmt: skip


def _paired_tables(variant: Runs, baseline: Runs) -> tuple[np.ndarray, np.ndarray] | None:
    if not variant or not baseline:
        return None
    common = sorted(set.intersection(*(set(r) for r in [*variant, *baseline])))
    if not common:
        return None
    v = np.array([[r[s] for s in common] for r in variant], float)  # (R_v, E)
    b = np.array([[r[s] for s in common] for r in baseline], float)  # (R_b, E)
    return v, b


def _method(v: np.ndarray, b: np.ndarray) -> Method:
    return Method.CROSSED if v.shape[0] > 1 and b.shape[0] > 1 else Method.EPISODES


def paired_difference(variant: Runs, baseline: Runs, *, level: float = 0.95) -> Interval | None:
    """mean(variant) − mean(baseline) on the episode seeds every run of both has, with its t interval
    (``difference_estimate``). -> None when they share no episode seed. ``method`` is ``episodes`` when
    a side has one run: that side's training-seed spread is not measured."""
    tables = _paired_tables(variant, baseline)
    if tables is None:
        return None
    v, b = tables
    est = _sample(v[0] - b[0]) if v.shape[0] == b.shape[0] == 1 else difference_estimate(v, b)  # paired t
    clip = (-1.0, 1.0) if _clip([*v.flat, *b.flat]) == (0.0, 1.0) else (-math.inf, math.inf)
    return _interval(est, float(v.mean() - b.mean()), level=level, clip=clip, n_runs=v.shape[0],
                     n_episodes=v.shape[1], method=_method(v, b))  # fmt: skip


def probability_of_improvement(better: Runs, other: Runs, *, level: float = 0.95) -> Interval | None:
    """P(better > other): the chance that on a random scene a random training run of ``better`` scores
    above a random one of ``other`` (ties count 1/2), averaged over the shared episode seeds (each seed
    plays the part of one of rliable's tasks). Interval: ``improvement_estimate``, clipped to [0, 1].
    -> None when they share no episode seed."""
    tables = _paired_tables(better, other)
    if tables is None:
        return None
    a, b = tables
    est = improvement_estimate(a, b) if a.size * b.size > 1 else None
    point = float(improvement_table(a, b).mean())
    return _interval(est, point, level=level, clip=(0.0, 1.0), n_runs=a.shape[0], n_episodes=a.shape[1],
                     method=_method(a, b))  # fmt: skip


# --- power ---------------------------------------------------------------------------------------------


def detectable_difference(se: float, df: float, *, alpha: float = 0.05, power: float = 0.8) -> float:
    """The smallest true difference a two-sided t test at ``alpha`` on an estimate with standard error
    ``se`` and ``df`` degrees of freedom rejects with probability ``power`` (noncentral t)."""
    from scipy import optimize, stats

    if not (0 < alpha < 1 and 0 < power < 1):
        raise ValueError(f"alpha and power must be in (0, 1), got {alpha}, {power}")
    if se <= 0:
        return 0.0
    df = min(df, 1e6)
    crit = stats.t.ppf(1 - alpha / 2, df)

    def reject(nc: float) -> float:
        wrong_side = np.nan_to_num(stats.nct.cdf(-crit, df, nc))  # scipy gives nan far in the tail, where it is ~0
        return stats.nct.sf(crit, df, nc) + wrong_side - power

    nc = optimize.brentq(reject, 0.0, 3 * crit + 10)  # power 0.8 needs about crit + 1 (wider at df 1)
    return float(nc * se)


@dataclass(frozen=True, kw_only=True)
class Spread:
    """The parts of a paired comparison's variance, as standard deviations (score units): between the
    training seeds of each side, of the variant × scene difference, and of the residual episode noise of
    each side. ``from_runs`` estimates them from measured cells."""

    seed_a: float
    seed_b: float
    scene: float
    episode_a: float
    episode_b: float

    def __post_init__(self) -> None:
        for name in ("seed_a", "seed_b", "scene", "episode_a", "episode_b"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"Spread.{name} must be >= 0, got {getattr(self, name)}")

    @classmethod
    def from_runs(cls, variant: Runs, baseline: Runs) -> Spread | None:
        """From two cells on shared episode seeds, each with >= 2 runs and >= 2 episodes; else None."""
        tables = _paired_tables(variant, baseline)
        if tables is None or min(tables[0].shape[0], tables[1].shape[0], tables[0].shape[1]) < 2:
            return None
        v, b = tables
        e = v.shape[1]
        (rv, _, resv), (rb, _, resb) = _two_way(v), _two_way(b)
        d = v.mean(axis=0) - b.mean(axis=0)
        scene = d.var(ddof=1) - resv / v.shape[0] - resb / b.shape[0]
        return cls(seed_a=math.sqrt(max(rv - resv, 0) / e), seed_b=math.sqrt(max(rb - resb, 0) / e),
                   scene=math.sqrt(max(scene, 0)), episode_a=math.sqrt(resv), episode_b=math.sqrt(resb))  # fmt: skip

    def rejection(self, gap: float, n_seeds: int, n_episodes: int, *, level: float = 0.95, sims: int = 2000) -> float:
        """How often the report's paired interval (``difference_estimate``) excludes 0 when the true
        difference is ``gap``: simulated on normal scores with this spread (seeded: the same answer each
        time). A shift moves the estimate, not its variance, so one simulation serves every gap."""
        return float(self._rejects(np.atleast_1d(gap), n_seeds, n_episodes, level, sims)[0])

    def _rejects(self, gaps: np.ndarray, n: int, e: int, level: float, sims: int) -> np.ndarray:
        if n < 2 or e < 2:
            raise ValueError(f"a power calculation needs >= 2 seeds and >= 2 episodes, got {n}, {e}")
        rng = np.random.default_rng(0)
        a = rng.normal(0, self.seed_a, (sims, n, 1)) + rng.normal(0, self.episode_a, (sims, n, e))
        a = a + rng.normal(0, self.scene, (sims, 1, e))
        b = rng.normal(0, self.seed_b, (sims, n, 1)) + rng.normal(0, self.episode_b, (sims, n, e))
        est = difference_estimate(a, b)
        low, high = est.bounds(level, (-math.inf, math.inf))
        half, centre = (high - low) / 2, est.mean  # (sims,)
        shifted = centre[None, :] + gaps[:, None]
        return ((shifted > half) | (shifted < -half)).mean(axis=1)

    def detectable(self, n_seeds: int, n_episodes: int, *, power: float = 0.8, level: float = 0.95) -> float:
        """The smallest true difference the paired interval at ``n_seeds`` per side × ``n_episodes``
        excludes 0 for with probability ``power`` (α = 1 − level)."""
        from scipy import optimize

        scale = max(self.seed_a + self.seed_b + self.scene + self.episode_a + self.episode_b, 1e-12)

        def short(gap: float) -> float:
            return float(self._rejects(np.array([gap]), n_seeds, n_episodes, level, 2000)[0]) - power

        hi = scale
        while short(hi) < 0:
            hi *= 2
        return float(optimize.brentq(short, 0.0, hi, xtol=1e-4 * scale))

    def seeds_needed(self, gap: float, n_episodes: int, *, power: float = 0.8, most: int = 200) -> int | None:
        """The fewest training seeds per side at which a difference of ``gap`` is found with ``power``;
        None if more than ``most`` (or never: the variant × scene term alone can be too wide)."""
        if gap <= 0:
            raise ValueError(f"gap must be > 0, got {gap}")

        def enough(n: int) -> bool:
            return self.rejection(gap, n, n_episodes, sims=1000) >= power

        if not enough(most):
            return None
        lo, hi = 2, most
        while lo < hi:  # the rejection rate grows with the seeds
            mid = (lo + hi) // 2
            lo, hi = (lo, mid) if enough(mid) else (mid + 1, hi)
        return lo
