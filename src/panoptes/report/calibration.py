"""How often the report's 95 % intervals hold the truth, on constructed results whose truth is known.

``python -m panoptes.report.calibration [--trials N] [--seed S]`` prints one JSON line per setting of
the grid (the protocol's 3 training seeds × 10 episodes; training-seed spread 0–0.25, episode spread
0.1–0.2; scenes shared by every run or not; scores clipped to [0, 1] or Beta-distributed) with the
coverage of the cell interval, the paired difference (variant − whole_body) and the probability of
improvement, then one line per power setting: the detectable difference at 3 seeds and the rate at
which the paired interval excludes zero when the true difference is that large (it should be 0.80).

The model of one score: training run r, episode seed j of side k (whole_body or the variant)
    p = μ_k + a_r + s_j + g_j·[k is the variant],   a_r ~ N(0, seed), s_j ~ N(0, scene), g_j ~ N(0, inter)
    clipped-normal: y = clip(p + e, 0, 1), e ~ N(0, episode);  beta: y ~ Beta with mean clip(p, .05, .95)
    and standard deviation ``episode``.
The true cell mean is E[y] (closed form), the true P(whole_body > variant) a Monte Carlo estimate over
10⁶ pairs.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
from dataclasses import asdict, dataclass

import numpy as np

from panoptes.report.stats import Spread, cell_estimate, difference_estimate, improvement_estimate, improvement_table

FAMILIES = ("clipped-normal", "beta")
SEED_SPREADS = (0.0, 0.05, 0.10, 0.15, 0.25)
EPISODE_SPREADS = (0.1, 0.2)
SCENES = {"independent": (0.0, 0.0), "shared": (0.15, 0.05)}  # (scene, variant x scene) standard deviations


@dataclass(frozen=True, kw_only=True)
class Setting:
    family: str
    seed: float  # training-seed spread (sd of a run's mean), both sides
    episode: float
    scenes: str  # a key of SCENES
    seeds: int = 3
    episodes: int = 10
    baseline_mean: float = 0.6  # whole_body
    variant_mean: float = 0.45

    def __post_init__(self) -> None:
        if self.family not in FAMILIES:
            raise ValueError(f"family must be one of {FAMILIES}, got {self.family!r}")
        if self.scenes not in SCENES:
            raise ValueError(f"scenes must be one of {sorted(SCENES)}, got {self.scenes!r}")


def grid() -> list[Setting]:
    return [Setting(family=f, seed=s, episode=e, scenes=sc)
            for f, s, e, sc in itertools.product(FAMILIES, SEED_SPREADS, EPISODE_SPREADS, SCENES)]  # fmt: skip


def _clipped_mean(mu: float, sd: float, lo: float, hi: float) -> float:
    """E[clip(X, lo, hi)] for X ~ N(mu, sd²)."""
    from scipy.stats import norm

    if sd == 0:
        return min(max(mu, lo), hi)

    def above(c: float) -> float:  # E[max(X - c, 0)]
        z = (mu - c) / sd
        return (mu - c) * norm.cdf(z) + sd * norm.pdf(z)

    return lo + above(lo) - above(hi)


def _scores(setting: Setting, mu: float, scene: np.ndarray, inter: np.ndarray | None, rng, n: int) -> np.ndarray:
    """(n, R, E) scores of one side; ``scene`` (n, E) shared with the other side."""
    r, e = setting.seeds, setting.episodes
    p = mu + rng.normal(0, setting.seed, (n, r, 1)) + scene[:, None, :]
    if inter is not None:
        p = p + inter[:, None, :]
    if setting.family == "clipped-normal":
        return np.clip(p + rng.normal(0, setting.episode, (n, r, e)), 0, 1)
    p = np.clip(p, 0.05, 0.95)
    k = p * (1 - p) / setting.episode**2 - 1
    return rng.beta(p * k, (1 - p) * k)


def _truth(setting: Setting, rng) -> dict[str, float]:
    scene, inter = SCENES[setting.scenes]
    lo, hi = (0.0, 1.0) if setting.family == "clipped-normal" else (0.05, 0.95)
    extra = setting.episode**2 if setting.family == "clipped-normal" else 0.0
    base = _clipped_mean(setting.baseline_mean, math.sqrt(setting.seed**2 + scene**2 + extra), lo, hi)
    var = _clipped_mean(setting.variant_mean, math.sqrt(setting.seed**2 + scene**2 + inter**2 + extra), lo, hi)
    n = 1_000_000  # P(whole_body > variant) on one shared scene, independent training runs
    flat = Setting(**{**asdict(setting), "seeds": 1, "episodes": 1})
    s = rng.normal(0, scene, (n, 1))
    b = _scores(flat, setting.baseline_mean, s, None, rng, n)
    v = _scores(flat, setting.variant_mean, s, rng.normal(0, inter, (n, 1)), rng, n)
    return {"cell": base, "difference": var - base, "improvement": float(improvement_table(b, v).mean())}


def coverage(setting: Setting, *, trials: int, seed: int = 0, level: float = 0.95) -> dict:
    """Fraction of ``trials`` constructed matrices whose interval holds the truth, per interval; with
    the mean interval widths."""
    rng = np.random.default_rng(seed)
    truth = _truth(setting, rng)
    scene_sd, inter_sd = SCENES[setting.scenes]
    scene = rng.normal(0, scene_sd, (trials, setting.episodes))
    b = _scores(setting, setting.baseline_mean, scene, None, rng, trials)
    v = _scores(setting, setting.variant_mean, scene, rng.normal(0, inter_sd, scene.shape), rng, trials)
    out = {}
    for name, est, clip in (
        ("cell", cell_estimate(b), (0.0, 1.0)),
        ("difference", difference_estimate(v, b), (-1.0, 1.0)),
        ("improvement", improvement_estimate(b, v), (0.0, 1.0)),
    ):
        low, high = est.bounds(level, clip)
        out[name] = float(np.mean((low <= truth[name]) & (truth[name] <= high)))
        out[f"{name}_width"] = float(np.mean(high - low))
    return {**asdict(setting), "trials": trials, "truth": truth, "coverage": {k: out[k] for k in truth},
            "width": {k: round(out[f"{k}_width"], 4) for k in truth}}  # fmt: skip


def power_check(seed_sd: float, episode_sd: float, scene_sd: float, *, trials: int, seed: int = 0) -> dict:
    """The detectable difference at 3 seeds × 10 episodes for this spread (unclipped normal scores, so
    the spread is exactly the model's), and how often the paired 95 % interval excludes 0 when the
    true difference is that large."""
    spread = Spread(seed_a=seed_sd, seed_b=seed_sd, scene=scene_sd, episode_a=episode_sd, episode_b=episode_sd)
    mde = spread.detectable(3, 10)
    rng = np.random.default_rng(seed)
    b = rng.normal(0, seed_sd, (trials, 3, 1)) + rng.normal(0, episode_sd, (trials, 3, 10))
    v = mde + rng.normal(0, seed_sd, (trials, 3, 1)) + rng.normal(0, episode_sd, (trials, 3, 10))
    v = v + rng.normal(0, scene_sd, (trials, 1, 10))
    low, high = difference_estimate(v, b).bounds(0.95, (-np.inf, np.inf))
    return {"seed": seed_sd, "episode": episode_sd, "scene": scene_sd, "seeds": 3, "episodes": 10,  # not a key: a row of the coverage printout
            "detectable_80": round(mde, 4), "rejects": float(np.mean((low > 0) | (high < 0))), "trials": trials,
            "seeds_for": {str(g): spread.seeds_needed(g, 10) for g in (0.05, 0.10, 0.20, 0.555, 0.833)}}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m panoptes.report.calibration", description=__doc__.split("\n\n")[0])
    p.add_argument("--trials", type=int, default=4000, help="constructed matrices per setting (default 4000)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    a = p.parse_args(argv)
    if a.trials < 2:
        p.error(f"--trials must be at least 2, got {a.trials}")
    for k, s in enumerate(grid()):
        sys.stdout.write(json.dumps({"kind": "coverage", **coverage(s, trials=a.trials, seed=a.seed + k)}) + "\n")
    for k, (sd, ep, sc) in enumerate(itertools.product((0.05, 0.10, 0.20), (0.1, 0.2), (0.0, 0.05))):
        row = power_check(sd, ep, sc, trials=a.trials, seed=a.seed + 1000 + k)
        sys.stdout.write(json.dumps({"kind": "power", **row}) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
