"""``panoptes report``: Markdown tables of success per variant and scenario (95 % t intervals over the
training seeds and shared scenes, n, paired differences from whole_body, the probability of
improvement, what the protocol can detect, training compute) and a bar chart in the style of the
paper's figures (one group per scenario, one bar per variant, error bars = the 95 % interval). The
reference rows (scripted expert, do-nothing) come first and last. The statistics are in
``panoptes.report.stats``."""

from __future__ import annotations

from pathlib import Path

from panoptes.report.results import EvalRun, RunEpisodes, latest, read_episodes, read_runs, table
from panoptes.report.stats import Interval, Method, Spread, cell_interval, paired_difference, probability_of_improvement

REFERENCE_FIRST = ("expert",)
REFERENCE_LAST = ("do-nothing",)
BASELINE = "whole_body"  # the paper's method: every other row is compared with it
SCENARIO_ORDER = ("nominal", "camera-dropout", "camera-latency", "unseen-colours", "unseen-objects", "robot-appearance")


def _order(names, first=(), last=(), known=()) -> list[str]:
    names = sorted(set(names), key=lambda n: (known.index(n) if n in known else len(known), n))
    head = [n for n in first if n in names]
    tail = [n for n in last if n in names]
    return head + [n for n in names if n not in head and n not in tail] + tail


POWER_GAPS = (0.10, 0.20)  # the paper gives its sweep baselines only in a figure: two round gaps instead


def markdown(episodes: list[RunEpisodes]) -> str:
    """Per task: the score table (mean, 95 % interval, n = runs x episodes), the paired differences
    from whole_body, P(whole_body > variant) with what the protocol can detect, and each variant's
    training compute."""
    lines = []
    for task in sorted({e.run.task for e in episodes}):
        eps = [e for e in episodes if e.run.task == task]
        variants = _order([e.run.variant for e in eps], REFERENCE_FIRST, REFERENCE_LAST)
        scenarios = _order([e.run.scenario for e in eps], known=SCENARIO_ORDER)

        lines += [f"### {task}", "", "Score (the paper's metric, %): mean over the runs and their episodes, 95 % t "
                  "interval in brackets over the training seeds and the shared evaluation scenes (never narrower "
                  "than the t interval over the seed means; `panoptes.report.stats`); n = runs × episodes per run. "
                  "*episodes only*: one run, its training-seed spread not measured; the reference rows pool "
                  "their runs (a fixed policy: no training seeds).", ""]  # fmt: skip
        lines += ["| variant | " + " | ".join(scenarios) + " | training: steps, minutes (per run) |",
                  "|---|" + "---|" * (len(scenarios) + 1)]  # fmt: skip
        for v in variants:
            label = f"{v} (upper bound)" if v in REFERENCE_FIRST else f"{v} (lower bound)" if v in REFERENCE_LAST else v
            row = [_fmt(_cell(eps, v, s)) for s in scenarios]
            lines.append(f"| {label} | " + " | ".join(row) + f" | {_compute([e for e in eps if e.run.variant == v])} |")
        others = [v for v in variants if v not in (BASELINE, *REFERENCE_FIRST, *REFERENCE_LAST)]
        if any(_cell(eps, BASELINE, s) for s in scenarios) and others:
            lines += ["", f"Paired difference from {BASELINE} (percentage points, on the evaluation seeds both have; "
                      "95 % interval: Welch over the two sides' seed means, plus the variant × scene spread when "
                      "the scenes differ):", "",
                      f"| variant − {BASELINE} | " + " | ".join(scenarios) + " |", "|---|" + "---|" * len(scenarios)]  # fmt: skip
            for v in others:
                lines.append(
                    f"| {v} | "
                    + " | ".join(_fmt_diff(_cell(eps, v, s), _cell(eps, BASELINE, s)) for s in scenarios)
                    + " |"
                )
            gaps = " / ".join(f"{100 * g:.0f}" for g in POWER_GAPS)
            lines += ["", f"Probability of improvement P({BASELINE} > variant): on a random scene, a random {BASELINE} "
                      "training run scores above a random run of the variant (ties ½), with its 95 % interval. "
                      "*Detectable*: the smallest paired difference this protocol finds 80 % of the time at α = "
                      f"0.05, from the spread measured here; *seeds for {gaps} pp*: training seeds per side "
                      "needed to detect such a gap (same episodes).", "",
                      f"| variant | scenario | P({BASELINE} > variant) | detectable (pp) | seeds for {gaps} pp |",
                      "|---|---|---|---|---|"]  # fmt: skip
            for v in others:
                for s in scenarios:
                    mine, base = _cell(eps, v, s), _cell(eps, BASELINE, s)
                    if mine and base:
                        lines.append(f"| {v} | {s} | " + " | ".join(_fmt_power(mine, base)) + " |")
        lines.append("")
    return "\n".join(lines)


def _cell(eps: list[RunEpisodes], variant: str, scenario: str) -> list[RunEpisodes]:
    return [e for e in eps if e.run.variant == variant and e.run.scenario == scenario]


def _runs(eps: list[RunEpisodes]) -> tuple[list[dict[int, float]], bool]:
    """Each run's episode seed -> score (a run logged without episodes: its mean score, under a seed of its
    own), and whether they pool (no training seeds: repeated evaluations of one fixed policy)."""
    runs = [e.by_seed() or {-(k + 1): e.run.score} for k, e in enumerate(eps)]
    return runs, all(e.run.train_seed is None for e in eps)


def _interval(eps: list[RunEpisodes]) -> Interval:
    runs, pooled = _runs(eps)
    return cell_interval(runs, pooled=pooled)


def _fmt(eps: list[RunEpisodes]) -> str:
    if not eps:
        return "–"
    iv = _interval(eps)
    per_run = {len(e.scores) for e in eps}
    n = (
        f"{iv.n_runs}×{per_run.pop()}"
        if len(per_run) == 1
        else f"{iv.n_runs} runs, {sum(map(len, _runs(eps)[0]))} episodes"
    )
    pooled = _runs(eps)[1]
    note = "; episodes only" if iv.n_runs == 1 else "; pooled" if pooled else ""
    note += {Method.RUN_MEANS: "; run means", Method.NONE: "; no interval"}.get(iv.method, "")
    if iv.method is Method.NONE:
        return f"{100 * iv.mean:.1f} (n={n}{note})"
    return f"{100 * iv.mean:.1f} [{100 * iv.low:.1f}, {100 * iv.high:.1f}] (n={n}{note})"


def _fmt_diff(eps: list[RunEpisodes], base: list[RunEpisodes]) -> str:
    d = paired_difference(_runs(eps)[0], _runs(base)[0]) if eps and base else None
    if d is None:
        return "–"
    note = ", episodes only" if d.method is Method.EPISODES else ", no interval" if d.method is Method.NONE else ""
    span = "" if d.method is Method.NONE else f" [{100 * d.low:+.1f}, {100 * d.high:+.1f}]"
    return f"{100 * d.mean:+.1f}{span} ({d.n_runs} vs {len(base)} runs, {d.n_episodes} seeds){note}"


def _fmt_power(eps: list[RunEpisodes], base: list[RunEpisodes]) -> list[str]:
    """[P(baseline > variant) with its interval, detectable difference, seeds needed per gap]."""
    runs, base_runs = _runs(eps)[0], _runs(base)[0]
    p = probability_of_improvement(base_runs, runs)
    if p is None:
        return ["–", "–", "–"]
    poi = f"{p.mean:.2f}" + ("" if p.method is Method.NONE else f" [{p.low:.2f}, {p.high:.2f}]")
    spread = Spread.from_runs(runs, base_runs)
    if spread is None:
        return [poi, "– (needs ≥ 2 runs a side)", "–"]
    seeds = min(len(runs), len(base_runs))
    gap = spread.detectable(seeds, p.n_episodes)
    detect = f"{100 * gap:.1f} at {seeds} seeds" if gap <= 1 else f"> 100 at {seeds} seeds"
    need = [spread.seeds_needed(g, p.n_episodes) for g in POWER_GAPS]
    return [poi, detect, " / ".join("> 1000" if n is None else str(n) for n in need)]


def _compute(runs: list[RunEpisodes]) -> str:
    steps = sorted({r.train_steps for r in runs if r.train_steps is not None})
    minutes = [r.train_minutes for r in runs if r.train_minutes is not None]
    if not steps:
        return "–"
    s = f"{steps[0]}" if len(steps) == 1 else f"{steps[0]}–{steps[-1]}"
    return f"{s} steps, {min(minutes):.1f}–{max(minutes):.1f} min" if minutes else f"{s} steps"


def bar_chart(runs: list[EvalRun], path: Path, task: str, episodes: list[RunEpisodes] | None = None) -> Path:
    """Error bars: the report's 95 % interval when ``episodes`` are given, else the spread over runs."""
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
                iv = _interval(mine) if mine else None
                if iv is not None and iv.method is not Method.NONE:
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
