"""``panoptes bench inference|train|data|sim|encoder|fk|all|report``: benchmarks that print one JSON line per figure.

Each figure carries its median and spread over ``--repeats``, the machine, the threads and the
configuration; ``--baseline`` adds the naive path, measured in the same run, and the ratio to it.
``all`` runs the standard set (what ``make bench`` runs). ``--record`` appends the run's figures to the
result records (``docs/results/``); ``report`` writes ``docs/results.md`` from them (``make results``).
"""

from __future__ import annotations

import argparse
import importlib
import shlex
import sys

from panoptes.errors import ConfigError

PAPER = "experiments/sweep/whole_body.yaml"
CPU = "experiments/sweep/cpu.yaml"

# name -> (module, help, default experiment, default repeats)
BENCHES = {
    "inference": ("panoptes.lab.bench.inference", "raw frames to an action chunk: engine vs naive path", PAPER, 5),
    "train": (
        "panoptes.lab.bench.train",
        "training samples/s and peak memory, with and without the feature cache",
        PAPER,
        3,
    ),
    "data": ("panoptes.lab.bench.data", "the shard loader against a raw decode loop over the same shards", PAPER, 3),
    "sim": ("panoptes.lab.bench.sim", "simulator step and render, collection and closed-loop evaluation", CPU, 5),
    "encoder": ("panoptes.lab.bench.encoder", "the frozen encoder's images/s: its inference copy vs eager", CPU, 5),
    "fk": ("panoptes.lab.bench.fk", "forward kinematics of the camera poses", PAPER, 20),
    "precision": ("panoptes.lab.bench.precision", "bf16 against fp32 actions of the inference engine", PAPER, 3),
    "serve": (
        "panoptes.lab.bench.serve",
        "a chunk through `panoptes serve` on the loopback against local; JPEG encoding and request bytes",
        CPU,
        20,
    ),
    "contention": (
        "panoptes.lab.bench.contention",
        "training, cache build, chunk and collection with a core busy, against without, same command",
        CPU,
        2,
    ),
}


def register(sub: argparse._SubParsersAction) -> None:
    bench = sub.add_parser("bench", help="benchmarks: one JSON line per figure (see docs/benchmarks.md)")
    kinds = bench.add_subparsers(dest="bench_command", metavar="BENCH")
    kinds.required = True
    for name, (module, help_text, experiment, repeats) in BENCHES.items():
        p = kinds.add_parser(name, help=help_text)
        _common(p, experiment, repeats)
        importlib.import_module(module).add_arguments(p)
        p.set_defaults(func=_runner(module))
    a = kinds.add_parser("all", help="the standard set: every bench, paper and cpu configurations, with baselines")
    a.add_argument("--quick", action="store_true", help="fewer repeats (a smoke run, not figures to quote)")
    a.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    _record_argument(a)
    a.set_defaults(func=run_all)
    r = kinds.add_parser("report", help="write docs/results.md from the result records in docs/results/*.jsonl")
    r.add_argument("--results", default="docs/results", help="the folder of *.jsonl records (default docs/results)")
    r.add_argument("--out", default="docs/results.md", help="the page to write (default docs/results.md)")
    r.set_defaults(func=run_report)


def _record_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--record",
        nargs="?",
        const="docs/results/bench.jsonl",
        default=None,
        metavar="FILE.jsonl",
        help="append this run's figures as result records (default file docs/results/bench.jsonl), with the "
        "command, date, git commit, machine, load and whether the machine was quiet; then run `make results`",
    )


def _common(p: argparse.ArgumentParser, experiment: str, repeats: int) -> None:
    p.add_argument("--experiment", default=experiment, help="experiment file")
    p.add_argument("--baseline", action="store_true", help="also measure the naive path in the same run")
    p.add_argument("--repeats", type=int, default=repeats, help=f"timed repeats per variant (default {repeats})")
    p.add_argument(
        "--threads", type=int, default=None, help="torch threads (default: the free cores, see panoptes.threads)"
    )
    p.add_argument(
        "--contend",
        type=int,
        default=0,
        metavar="N",
        help="start N busy processes (one core each) for the duration of the run: throughput with other work",
    )
    p.add_argument(
        "--contend-after",
        type=float,
        default=0.0,
        metavar="S",
        help="start the --contend processes S seconds into the run instead of before it (the thread count "
        "then has to follow the load mid-run)",
    )
    p.add_argument(
        "--weights", default="random", help="encoder.weights (default random: speed does not depend on them)"
    )
    _record_argument(p)
    p.add_argument("overrides", nargs="*", help="config overrides such as diffusion.inference_steps=8")


def _runner(module: str):
    def run(args: argparse.Namespace) -> int:
        from panoptes.lab.bench import common

        if args.repeats < 1:
            raise ConfigError(f"--repeats must be >= 1, got {args.repeats}")
        if args.contend < 0:
            raise ConfigError(f"--contend must be >= 0, got {args.contend}")
        if args.contend_after < 0:
            raise ConfigError(f"--contend-after must be >= 0, got {args.contend_after}")
        if args.record and not args.record.endswith(".jsonl"):
            raise ConfigError(f"--record takes a FILE.jsonl, got {args.record!r}; put --record after the overrides")
        from panoptes.lab.bench.records import quiet_now

        quiet = quiet_now() if args.record else None  # before our own busy processes start
        if args.record:
            common.EMITTED = []
        try:
            with common.busy_processes(args.contend, delay_s=args.contend_after):
                common.CONTEND, common.CONTEND_AFTER = args.contend, args.contend_after
                try:
                    common.set_threads(args.threads)  # after the busy processes started: the free cores see them
                    importlib.import_module(module).run(args)
                finally:
                    common.CONTEND, common.CONTEND_AFTER = 0, 0.0
            if args.record:
                _append_records(args.record, common.EMITTED, quiet)
        finally:
            common.EMITTED = None
        return 0

    return run


def _command() -> str:
    """The command that ran, as a user would type it, without ``--record``."""
    argv = list(sys.argv[1:])
    if "--record" in argv:
        i = argv.index("--record")
        del argv[i : i + (2 if i + 1 < len(argv) and argv[i + 1].endswith(".jsonl") else 1)]
    argv = [a for a in argv if not a.startswith("--record=")]
    return shlex.join(["panoptes", *argv])


def _append_records(path: str, figures: list[dict], quiet: bool | None) -> None:
    from panoptes.lab.bench import records
    from panoptes.lab.bench.common import log

    n = records.append_run(path, figures, command=_command(), quiet=quiet)
    log(f"{n} record(s) appended to {path} (quiet machine: {quiet}); `make results` rewrites docs/results.md")


def run_report(args: argparse.Namespace) -> int:
    from panoptes.lab.bench import records

    page = records.write_page(args.results, args.out)
    print(f"wrote {page} from {args.results}/*.jsonl")
    return 0


def standard_set(quick: bool = False) -> list[list[str]]:
    """The argument lists ``bench all`` runs, in order (what docs/benchmarks.md lists)."""
    r = lambda n: ["--repeats", "2" if quick else str(n)]  # noqa: E731
    return [
        ["inference", "--experiment", PAPER, "--baseline", "--memory", "--compile", "encoder", *r(5)],
        ["inference", "--experiment", CPU, "--baseline", "--compile", "encoder,denoiser", *r(20)],
        ["train", "--experiment", PAPER, "--baseline", "--ema-compare", "--batch-size", "2", *r(3)],
        ["train", "--experiment", CPU, "--baseline", "--jitter-variants", "2", *r(5)],
        ["data", "--baseline", "--memory", *r(3)],
        ["fk", "--baseline", *r(20)],
        ["sim", "--experiment", CPU, "--baseline", *r(5)],
        ["contention", "--experiment", CPU, "--busy", "1", "--repeats", "1" if quick else "2"],
    ]


def run_all(args: argparse.Namespace) -> int:
    from panoptes.cli.main import build_parser

    parser = build_parser()
    threads = ["--threads", str(args.threads)] if args.threads else []
    record = ["--record", args.record] if args.record else []
    for argv in standard_set(args.quick):
        if argv[0] == "contention":  # each process chooses its threads from the free cores: the point
            threads = []
        ns = parser.parse_args(["bench", *argv[:1], *threads, *record, *argv[1:]])
        ns.func(ns)
    return 0
