"""``panoptes report``: Markdown tables of success per variant and scenario (95 % bootstrap intervals,
n, paired differences from whole_body, training compute) and a bar chart in the style of the paper's
figures (one group per scenario, one bar per variant, error bars = the 95 % interval). The reference
rows (scripted expert, do-nothing) come first and last."""

from __future__ import annotations

from pathlib import Path

from panoptes.report.bootstrap import bootstrap_ci, paired_difference_runs
from panoptes.report.results import EvalRun, RunEpisodes, latest, read_episodes, read_runs, table

REFERENCE_FIRST = ("expert",)
REFERENCE_LAST = ("do-nothing",)
BASELINE = "whole_body"  # the paper's method: every other row is compared with it
SCENARIO_ORDER = ("nominal", "camera-dropout", "camera-latency", "unseen-colours", "unseen-objects", "robot-appearance")


def _order(names, first=(), last=(), known=()) -> list[str]:
    names = sorted(set(names), key=lambda n: (known.index(n) if n in known else len(known), n))
    head = [n for n in first if n in names]
    tail = [n for n in last if n in names]
    return head + [n for n in names if n not in head and n not in tail] + tail


def markdown(episodes: list[RunEpisodes]) -> str:
    """Per task: the score table (mean, 95 % two-level bootstrap interval, n = runs x episodes), the
    paired differences from whole_body, and each variant's training compute."""
    lines = []
    for task in sorted({e.run.task for e in episodes}):
        eps = [e for e in episodes if e.run.task == task]
        variants = _order([e.run.variant for e in eps], REFERENCE_FIRST, REFERENCE_LAST)
        scenarios = _order([e.run.scenario for e in eps], known=SCENARIO_ORDER)

        lines += [f"### {task}", "", "Score (the paper's metric, %): mean of the runs' mean episode scores, 95 % bootstrap "
                  "interval in brackets (training seeds resampled, then episodes within each); n = runs × episodes "
                  "per run. The reference rows pool their runs.", ""]  # fmt: skip
        lines += ["| variant | " + " | ".join(scenarios) + " | training: steps, minutes (per run) |",
                  "|---|" + "---|" * (len(scenarios) + 1)]  # fmt: skip
        for v in variants:
            label = f"{v} (upper bound)" if v in REFERENCE_FIRST else f"{v} (lower bound)" if v in REFERENCE_LAST else v
            row = [_fmt(_cell(eps, v, s)) for s in scenarios]
            lines.append(f"| {label} | " + " | ".join(row) + f" | {_compute([e for e in eps if e.run.variant == v])} |")
        others = [v for v in variants if v not in (BASELINE, *REFERENCE_FIRST, *REFERENCE_LAST)]
        if any(_cell(eps, BASELINE, s) for s in scenarios) and others:
            lines += ["", f"Paired difference from {BASELINE} (percentage points; the same evaluation seeds, 95 % "
                      "bootstrap interval: episode seeds drawn once for both, training seeds of each side apart):", "",
                      f"| variant − {BASELINE} | " + " | ".join(scenarios) + " |", "|---|" + "---|" * len(scenarios)]  # fmt: skip
            for v in others:
                lines.append(
                    f"| {v} | "
                    + " | ".join(_fmt_diff(_cell(eps, v, s), _cell(eps, BASELINE, s)) for s in scenarios)
                    + " |"
                )
        lines.append("")
    return "\n".join(lines)


def _cell(eps: list[RunEpisodes], variant: str, scenario: str) -> list[RunEpisodes]:
    return [e for e in eps if e.run.variant == variant and e.run.scenario == scenario]


def _fmt(eps: list[RunEpisodes]) -> str:
    if not eps:
        return "–"
    iv = bootstrap_ci([e.scores or [e.run.score] for e in eps])
    per_run = {len(e.scores) for e in eps}
    n = f"{iv.n_runs}×{per_run.pop()}" if len(per_run) == 1 else f"{iv.n_runs} runs, {iv.n_episodes} episodes"
    return f"{100 * iv.mean:.1f} [{100 * iv.low:.1f}, {100 * iv.high:.1f}] (n={n})"


def _fmt_diff(eps: list[RunEpisodes], base: list[RunEpisodes]) -> str:
    d = paired_difference_runs([e.by_seed() for e in eps], [e.by_seed() for e in base]) if eps and base else None
    if d is None:
        return "–"
    return f"{100 * d.mean:+.1f} [{100 * d.low:+.1f}, {100 * d.high:+.1f}] ({d.n_runs} vs {len(base)} runs, {d.n_episodes} seeds)"


def _compute(runs: list[RunEpisodes]) -> str:
    steps = sorted({r.train_steps for r in runs if r.train_steps is not None})
    minutes = [r.train_minutes for r in runs if r.train_minutes is not None]
    if not steps:
        return "–"
    s = f"{steps[0]}" if len(steps) == 1 else f"{steps[0]}–{steps[-1]}"
    return f"{s} steps, {min(minutes):.1f}–{max(minutes):.1f} min" if minutes else f"{s} steps"


def bar_chart(runs: list[EvalRun], path: Path, task: str, episodes: list[RunEpisodes] | None = None) -> Path:
    """Error bars: the 95 % bootstrap interval when ``episodes`` are given, else the spread over runs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    cells = table(runs)
    variants = _order([r.variant for r in runs if r.task == task], REFERENCE_FIRST, REFERENCE_LAST)
    scenarios = _order([r.scenario for r in runs if r.task == task], known=SCENARIO_ORDER)
    fig, ax = plt.subplots(figsize=(max(4.0, 1.6 * len(scenarios) + 1.5), 3.2), dpi=150)
    width = 0.8 / max(len(variants), 1)
    colours = plt.get_cmap("tab10")
    for i, v in enumerate(variants):
        means = [100 * cells[(task, v, s)].mean if (task, v, s) in cells else np.nan for s in scenarios]
        if episodes is None:
            err = [100 * cells[(task, v, s)].std if (task, v, s) in cells else 0 for s in scenarios]
        else:
            err = np.zeros((2, len(scenarios)))  # (below, above) the mean
            for k, s in enumerate(scenarios):
                mine = [e for e in episodes if (e.run.task, e.run.variant, e.run.scenario) == (task, v, s)]
                if mine:
                    iv = bootstrap_ci([e.scores or [e.run.score] for e in mine])
                    err[:, k] = 100 * (iv.mean - iv.low), 100 * (iv.high - iv.mean)
        x = np.arange(len(scenarios)) + (i - (len(variants) - 1) / 2) * width
        colour = "0.35" if v in REFERENCE_FIRST else "0.75" if v in REFERENCE_LAST else colours(i % 10)
        hatch = "//" if v in REFERENCE_FIRST + REFERENCE_LAST else None
        bars = ax.bar(x, means, width * 0.92, yerr=err, capsize=2, label=v, color=colour, hatch=hatch,
                      edgecolor="white", linewidth=0.5, error_kw={"elinewidth": 0.8})  # fmt: skip
        for b, m in zip(bars, means):
            if np.isfinite(m):
                ax.text(b.get_x() + b.get_width() / 2, m + 1.5, f"{m:.0f}", ha="center", va="bottom", fontsize=6)
    ax.set_xticks(np.arange(len(scenarios)), scenarios, fontsize=8)
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 105)
    ax.set_title(task, fontsize=10)
    for side in ("top", "right"):
        ax.spines[side].set_visible(False)
    ax.yaxis.grid(True, linewidth=0.4, alpha=0.5)
    ax.set_axisbelow(True)
    ax.legend(fontsize=7, frameon=False, ncol=min(len(variants), 4), loc="upper center", bbox_to_anchor=(0.5, -0.15))
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)
    return path


def write_report(uri: str, experiment: str, out_dir: str | Path) -> dict[str, Path]:
    runs = read_runs(uri, experiment)
    if not runs:
        raise LookupError(f"no evaluation runs (tag panoptes.kind=eval) in experiment {experiment!r} at {uri}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    md = out / "report.md"
    written = {"markdown": md}
    text = ["# Simulation results", ""]
    episodes = read_episodes(uri, latest(runs))
    for task in sorted({r.task for r in runs}):
        png = bar_chart(runs, out / f"{task}.png", task, episodes)
        written[task] = png
    text.append(markdown(episodes))
    for task in sorted({r.task for r in runs}):
        text.append(f"![{task}]({task}.png)\n")
    md.write_text("\n".join(text))
    return written
