"""``panoptes bench contention``: throughput with one core taken by other work, against the same
workload without, in the same command.

Each workload runs as its own ``panoptes bench ...`` process, once as it is and once with
``--contend N`` (N busy processes beside it), alternating quiet and contended for ``--repeats``
rounds so that a slow spell of the machine hits both; the threads are whatever each process chooses
(``panoptes.threads``: the free cores) unless ``--threads`` is given. The workloads (the cpu
experiment):

- ``train``: training samples/s with the feature cache (``bench train``), and the cache build's
  images/s from the same runs;
- ``chunk``: one action chunk of the inference engine (``bench inference``);
- ``collect``: scripted-expert collection, episodes/min (``bench sim --skip step,eval``).

One figure per workload: the contended medians, with ``ratio.vs_quiet`` (contended throughput over
quiet throughput; for the chunk, quiet time over contended time) and the target (>= 0.6).
"quiet" means without our busy processes: on a machine other work shares, it is not quiet, so each
figure carries the load averages seen.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from statistics import median
from typing import Any

from panoptes.lab.bench.common import Figure, emit, log, target

TARGET_VS_QUIET = 0.6  # with one core busy, at least 0.6x of the quiet throughput
WORKLOADS = ("train", "chunk", "collect")

# workload -> (bench argv after the subcommand, [(figure, variant, name, higher_is_better)])
_PLANS = {
    "train": (
        ["train", "--repeats", "3", "--batch-size", "32"],  # batch 32: a smaller dataset to write and encode
        [
            ("samples_per_s", "cache", "train_samples_per_s", True),
            ("cache_build_images_per_s", "clean", "cache_build_images_per_s", True),
        ],
    ),
    "chunk": (["inference", "--repeats", "10"], [("chunk_s", "engine", "chunk_s", False)]),
    "collect": (
        ["sim", "--skip", "step,eval", "--episodes", "1", "--episode-seconds", "4"],
        [("collect_episodes_per_min", None, "collect_episodes_per_min", True)],
    ),
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--busy", type=int, default=1, help="busy processes in the contended runs (default 1)")
    p.add_argument("--workloads", default=",".join(WORKLOADS), help=f"comma-separated, among {', '.join(WORKLOADS)}")


def run(args: argparse.Namespace) -> list[dict[str, Any]]:
    workloads = [w.strip() for w in args.workloads.split(",") if w.strip()]
    unknown = sorted(set(workloads) - set(WORKLOADS))
    if unknown:
        raise SystemExit(f"--workloads must be among {list(WORKLOADS)}, got {unknown}")
    if args.busy < 1:
        raise SystemExit(f"--busy must be >= 1, got {args.busy}")
    if args.contend:
        raise SystemExit("bench contention starts its own busy processes (--busy N); do not add --contend")
    records = []
    for workload in workloads:
        argv, wanted = _PLANS[workload]
        seen: dict[str, dict[str, list[dict]]] = {"quiet": {}, "contended": {}}
        for r in range(args.repeats):
            for state in ("quiet", "contended") if r % 2 == 0 else ("contended", "quiet"):
                extra = ["--contend", str(args.busy)] if state == "contended" else []
                threads = ["--threads", str(args.threads)] if args.threads else []
                cmd = [
                    sys.executable,
                    "-m",
                    "panoptes.cli.main",
                    "bench",
                    *argv,
                    "--experiment",
                    args.experiment,
                    *threads,
                    *extra,
                    *args.overrides,
                ]
                log(f"contention: {workload} {state} (round {r + 1}/{args.repeats}), load {os.getloadavg()[0]:.2f}")
                for rec in _run(cmd):
                    for figure, variant, name, _ in wanted:
                        if rec["figure"] == figure and (variant is None or rec.get("variant") == variant):
                            seen[state].setdefault(name, []).append(rec)
        for figure, _variant, name, higher in wanted:
            quiet, busy = seen["quiet"].get(name, []), seen["contended"].get(name, [])
            if not quiet or not busy:
                raise RuntimeError(f"bench contention: no {figure} figure from the {workload} runs")
            q, c = median(x["median"] for x in quiet), median(x["median"] for x in busy)
            ratio = c / q if higher else q / c
            fig = Figure(
                bench="contention",
                figure=name,
                variant=f"busy{args.busy}",
                unit=quiet[0]["unit"],
                samples=[x["median"] for x in busy],
                config={"experiment": args.experiment, "workload": workload, "command": argv},
                ratio={"vs_quiet": ratio},
                target=target(
                    TARGET_VS_QUIET,
                    ratio,
                    at_most=False,
                    what=f"with {args.busy} core(s) busy, >= {TARGET_VS_QUIET}x the throughput without",
                ),
                extra={
                    "quiet_median": q,
                    "quiet_runs": [x["median"] for x in quiet],
                    "threads_quiet": [x["threads"] for x in quiet],
                    "threads_contended": [x["threads"] for x in busy],
                    "load_avg_quiet": [x["machine"]["load_avg_1min"] for x in quiet],
                    "load_avg_contended": [x["machine"]["load_avg_1min"] for x in busy],
                },
            )
            records.append(emit(fig))
    return records


def _run(cmd: list[str]) -> list[dict[str, Any]]:
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed with exit status {proc.returncode}:\n{proc.stderr[-3000:]}")
    return [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
