"""``make ablations TASK=sweep``: the paper's variants for one task, trained and evaluated as a matrix.

The matrix is a set of *cells*: one per (variant, training seed), which trains
``experiments/<task>/<variant>.yaml`` under the compute profile and then evaluates the checkpoint
closed-loop on each scenario, plus one *reference* cell per reference row (scripted expert,
do-nothing). Cells run on an engine (``panoptes.lab.matrix``): Ray by default (a local Ray on this
machine; ``--address`` or ``RAY_ADDRESS`` for a cluster), or ``--engine local`` (in this process,
one after another). The design note is ``docs/ablations.md``.

The protocol (the defaults; ``docs/ablations.md`` says why):
- 3 training seeds per variant, 10 evaluation episodes per cell and scenario (nominal,
  camera-dropout), every cell on the same evaluation seeds (``--eval-seed`` + k), so comparisons
  with whole_body are paired episode by episode;
- equal training *steps* for every variant (``--steps``; the epoch cap is lifted), the paper's rule;
  the minutes each run took are recorded beside the steps (MLflow metrics ``train/steps`` and
  ``train/minutes`` of the training run, which each evaluation run names in its tag
  ``panoptes.train_run``, and the report's compute column). ``--minutes`` switches to equal wall-clock;
- the sweep matrix runs on the paper's 24-block ``sweep`` scene with its low shelf.

Training runs go to the MLflow experiment ``panoptes-ablations-<task>``, evaluations to
``panoptes-eval`` (tagged with variant and seed), where ``panoptes report`` turns them into the table
with 95 % intervals and paired differences. One MLflow store for every cell: ``--mlflow-uri``
(a sqlite file here, a tracking server's ``http://`` URI on a cluster).

Run again, it continues: finished cells and evaluations are found on disk and skipped, a half-trained
cell resumes (``panoptes.lab.stages``, the stages ``make demo`` shares), each said so.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from panoptes.errors import ConfigError
from panoptes.lab.stages import DEMO_ACTION_NOISE, evaluate_or_reuse, finished_run, train_or_reuse, unfinished_run
from panoptes.signals import exit_code, handle_signals, signal_name

EXPERIMENTS = Path(__file__).resolve().parents[3] / "experiments"
# Under the cpu profile, a variant that trains its encoder on raw frames (no feature cache) gets a
# smaller batch: 64 windows x 42 frames through a ResNet-34 would need tens of GB of activations.
CPU_PROFILE_ADJUST = {"resnet_scratch": ["data.batch_size=8"]}
VARIANTS = {
    "sweep": ["whole_body", "top_down", "head", "neck", "resnet_scratch", "no_pose", "no_blink"],
    "unbox": ["whole_body", "top_down", "head", "no_pose", "no_blink"],
    "stow": ["whole_body", "top_down", "head", "no_pose", "no_blink"],
}
REFERENCES = ("expert", "do-nothing")  # panoptes.sim.evaluate.EXPERT / DO_NOTHING
# The demo's whole-body policy, the one configuration known to work closed-loop here, trained 2,385
# steps (README, "What make demo does"): every variant gets that many.
DEFAULT_STEPS = 2400
NO_EPOCH_CAP = 1_000_000  # with equal steps, the profile's epoch cap must not stop a run first
# Features and inference in fp32 on every machine: bf16 where the CPU has AMX would make other numbers.
PINNED_PRECISION = "fp32"
HELD_OUT_METRIC = "val/action_mae_rad"  # the sampled actions' mean error on the held-out episodes


@dataclass(frozen=True, kw_only=True)
class CellSpec:
    """Everything one cell needs, picklable: a worker process (or a Ray node) runs it from this alone."""

    variant: str  # a variant of the task, or a reference row
    seed: int | None  # training seed; None for a reference row
    experiment: str | None  # experiment file; None for a reference row
    overrides: tuple[str, ...] = ()
    profile: str | None = None
    sim_task: str
    scenarios: tuple[str, ...]
    eval_episodes: int
    eval_seed: int
    size: int
    task_overrides: dict[str, Any] = field(default_factory=dict)
    out: str
    mlflow_uri: str
    compute_rule: str
    eval_precision: str = "fp32"  # pinned: an AMX machine and one without must make the same cells

    @property
    def name(self) -> str:
        return self.variant if self.seed is None else f"{self.variant}/seed{self.seed}"


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m panoptes.lab.ablations", description=__doc__.splitlines()[0])
    p.add_argument("--task", default="sweep", choices=sorted(VARIANTS))
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="training seeds per variant")
    p.add_argument("--variants", nargs="+", default=None, help="a subset of the task's variants")
    p.add_argument(
        "--sim-task", default=None, help="simulator task (default: the task; sweep: the 24-block shelf scene)"
    )
    p.add_argument("--episodes", type=int, default=64, help="demonstrations to collect when the dataset is missing")
    p.add_argument("--eval-episodes", type=int, default=10, help="episodes per cell and scenario")
    p.add_argument("--eval-seed", type=int, default=100_000, help="episode k of every cell uses this + k (paired)")
    p.add_argument("--steps", type=int, default=None,
                   help="training steps per run (equal-steps rule); default: the budget the ledger's pilot chose "
                        f"(<ledger>/pilot.json), else {DEFAULT_STEPS}")  # fmt: skip
    p.add_argument("--minutes", type=float, default=None,
                   help="equal wall-clock instead: this many minutes per run (the epoch cap still applies)")  # fmt: skip
    p.add_argument("--workers", type=int, default=2, help="collection processes")
    p.add_argument("--episode-seconds", type=float, default=None, help="shorter sim episodes (tests)")
    p.add_argument("--action-noise", type=float, default=DEMO_ACTION_NOISE, help="DART noise while collecting (rad)")
    p.add_argument("--scenarios", nargs="+", default=["nominal", "camera-dropout"])
    p.add_argument("--size", type=int, default=96)
    p.add_argument("--profile", default=str(EXPERIMENTS / "cpu.yaml"), help="compute profile ('none': the paper's)")
    p.add_argument("--mlflow-uri", default="sqlite:///mlflow.db", help="one store for every cell (or http://server)")
    p.add_argument("--out", default="outputs/ablations")
    p.add_argument("--data", default=None, help="dataset folder (default data/ablations-<sim task>)")
    p.add_argument("--engine", default="ray", choices=["ray", "local"],
                   help="ray: cells as Ray tasks (local Ray, or --address); local: in this process, in turn")  # fmt: skip
    p.add_argument("--address", default=None, help="Ray cluster address (default: RAY_ADDRESS, else a local Ray)")
    p.add_argument("--parallel", type=int, default=1,
                   help="cells at once on a local Ray (default 1 on this 2-core CPU: see docs/ablations.md)")  # fmt: skip
    p.add_argument("--cell-cpus", type=float, default=2, help="CPUs each cell reserves (Ray)")
    p.add_argument("--cell-gpus", type=float, default=0, help="GPUs each cell reserves (Ray), e.g. 1 on a GPU cluster")
    p.add_argument("--ledger", default=None,
                   help="the results ledger: one record per finished cell, kept in git (default "
                        "docs/results/<task>-matrix); a cell recorded there is skipped on any machine")  # fmt: skip
    p.add_argument("--rerun", nargs="+", default=[], metavar="CELL",
                   help="run these cells again although the ledger has them (e.g. whole_body/seed0, expert)")  # fmt: skip
    p.add_argument("--only", nargs="+", default=None, metavar="CELL",
                   help="run only these cells of the matrix (e.g. expert do-nothing: the reference rows need "
                        "no demonstrations and no budget)")  # fmt: skip
    p.add_argument(
        "--commit-records",
        action="store_true",
        help="git-commit each cell's record as soon as it is written (only that file)",
    )
    p.add_argument("--pilot", action="store_true",
                   help="the training-budget pilot instead of the matrix: whole_body, seed 0, closed-loop "
                        "evaluations every --pilot-every steps up to --pilot-steps; writes <ledger>/pilot.json")  # fmt: skip
    p.add_argument("--pilot-every", type=int, default=1200)
    p.add_argument("--pilot-steps", type=int, default=4800)
    p.add_argument("--pilot-episodes", type=int, default=10, help="nominal episodes per pilot evaluation")
    p.add_argument("overrides", nargs="*", help="training overrides for every run, e.g. train.accelerator=gpu")
    args = p.parse_args(argv)
    args.steps_from = "--steps"
    if args.steps is None:
        args.steps, args.steps_from = pilot_budget(ledger_dir(args))
    return args


def pilot_budget(ledger: Path) -> tuple[int, str]:
    """The training budget when ``--steps`` is not given: the one the ledger's budget pilot chose, else
    ``DEFAULT_STEPS``. -> (steps, where it came from)."""
    path = ledger / "pilot.json"
    if not path.exists():
        return DEFAULT_STEPS, "the default"
    try:
        return int(json.loads(path.read_text())["choice"]["steps"]), f"the budget pilot ({path})"
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ConfigError(
            f"{path}: no readable choice.steps ({type(e).__name__}: {e}); repair it, or give --steps"
        ) from None


def ledger_dir(args: argparse.Namespace) -> Path:
    return Path(args.ledger) if args.ledger else Path("docs") / "results" / f"{args.task}-matrix"


def protocol(args: argparse.Namespace, sim_task: str) -> dict[str, Any]:
    """What every cell of one matrix shares: a ledger holds cells of one protocol only."""
    profile = None if args.profile == "none" else Path(args.profile).resolve()
    name = "none" if profile is None else (profile.relative_to(EXPERIMENTS).as_posix() if profile.is_relative_to(EXPERIMENTS) else str(profile))  # fmt: skip
    return {"task": args.task, "sim_task": sim_task, "compute_rule": _rule(args)[0], "profile": name,
            "scenarios": list(args.scenarios), "eval_episodes": args.eval_episodes, "eval_seed": args.eval_seed,
            "size": args.size, "demonstrations": args.episodes, "action_noise": args.action_noise,
            "episode_seconds": args.episode_seconds, "feature_precision": PINNED_PRECISION,
            "eval_precision": PINNED_PRECISION, "overrides": list(args.overrides)}  # fmt: skip


def _rule(args: argparse.Namespace) -> tuple[str, list[str]]:
    if args.minutes is not None:
        return f"equal wall-clock ({args.minutes} min)", [f"train.max_minutes={args.minutes}"]
    return f"equal steps ({args.steps})", [f"train.max_steps={args.steps}", f"train.max_epochs={NO_EPOCH_CAP}"]


def plan(args: argparse.Namespace, sim_task: str, data: Path) -> list[CellSpec]:
    """The matrix's cells: the reference rows first (cheap), then every (variant, seed), seed by seed:
    every variant's first seed before any variant's second, so a matrix stopped part-way (a machine
    that did not last) has already given one run of every row."""
    variants = args.variants or VARIANTS[args.task]
    unknown = sorted(set(variants) - set(VARIANTS[args.task]))
    if unknown:
        raise ConfigError(f"unknown variant(s) {unknown} for {args.task}; known: {VARIANTS[args.task]}")
    rule, budget = _rule(args)
    profile = None if args.profile == "none" else str(Path(args.profile).resolve())
    adjust = CPU_PROFILE_ADJUST if profile == str((EXPERIMENTS / "cpu.yaml").resolve()) else {}
    out, uri = str(Path(args.out).resolve()), _absolute_uri(args.mlflow_uri)
    common = dict(sim_task=sim_task, scenarios=tuple(args.scenarios), eval_episodes=args.eval_episodes,
                  eval_seed=args.eval_seed, size=args.size, out=out, mlflow_uri=uri, compute_rule=rule,
                  task_overrides={} if args.episode_seconds is None else {"episode_seconds": args.episode_seconds})  # fmt: skip
    cells = [CellSpec(variant=ref, seed=None, experiment=None, **common) for ref in REFERENCES]
    for seed in args.seeds:
        for variant in variants:
            overrides = (f"task={sim_task}", f"data.path={data.resolve()}", f"train.seed={seed}", f"tracking.uri={uri}",
                         f"tracking.experiment=panoptes-ablations-{args.task}", f"output_dir={out}/runs",
                         "train.progress_bar=false", f"data.feature_precision={PINNED_PRECISION}", *budget,
                         *adjust.get(variant, []), *args.overrides)  # fmt: skip
            cells.append(CellSpec(variant=variant, seed=seed, experiment=str(EXPERIMENTS / args.task / f"{variant}.yaml"),
                                  overrides=overrides, profile=profile, **common))  # fmt: skip
    return cells


def _absolute_uri(uri: str) -> str:
    """A relative sqlite path means the driver's folder; a worker may run elsewhere."""
    if uri.startswith("sqlite:///") and not uri.startswith("sqlite:////"):
        return "sqlite:///" + str(Path(uri.removeprefix("sqlite:///")).resolve())
    return uri


def run_cell(spec: CellSpec) -> dict[str, Any]:
    """Train (or reuse, or resume) one cell and evaluate it on every scenario. -> what happened."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from panoptes.sim.evaluate import EvalConfig

    record: dict[str, Any] = {"cell": spec.name, "variant": spec.variant, "seed": spec.seed, "evals": []}
    policy, tags = spec.variant, {}
    if spec.experiment is not None:
        record.update(_train(spec))
        policy = record["checkpoint"]
        tags = {"panoptes.train_seed": str(spec.seed), "panoptes.compute_rule": spec.compute_rule}
        if record.get("mlflow_run_id"):  # the report reads the run's steps and minutes from there
            tags["panoptes.train_run"] = record["mlflow_run_id"]
    for scenario in spec.scenarios:
        sub = "reference" if spec.seed is None else f"seed{spec.seed}"
        cfg = EvalConfig(task=spec.sim_task, scenario=scenario, episodes=spec.eval_episodes, seed=spec.eval_seed,
                         width=spec.size, height=spec.size, task_overrides=dict(spec.task_overrides),
                         out_dir=str(Path(spec.out) / "eval" / sub), mlflow_uri=spec.mlflow_uri,
                         experiment="panoptes-eval", variant=spec.variant, tags=tags,
                         precision=spec.eval_precision, video_episodes="extremes")  # fmt: skip
        t = time.perf_counter()
        r = evaluate_or_reuse(policy, cfg)
        record["evals"].append(
            {
                "scenario": scenario,
                "score_mean": r["score_mean"],
                "minutes": (time.perf_counter() - t) / 60,
                "episodes": [{"seed": e["seed"], "score": e["score"]} for e in r["episodes"]],
                "result": r.get("json"),
            }  # fmt: skip
        )
    import torch

    record["threads"] = torch.get_num_threads()
    return record


def _train(spec: CellSpec) -> dict[str, Any]:
    """Train, resume or reuse the cell's run. Its minutes are the sum of its fit segments (a resumed run
    adds the time before the stop; a segment cut short by SIGKILL is lost), kept in ``segments.json``."""
    from panoptes.config import load_experiment

    cfg = load_experiment(spec.experiment, list(spec.overrides), profiles=[spec.profile] if spec.profile else [])
    done = finished_run(cfg) is not None
    half = None if done else unfinished_run(cfg)
    status = "skipped (finished)" if done else "resumed" if half is not None else "trained"
    t = time.perf_counter()
    try:
        result = train_or_reuse(cfg, tags={"panoptes.variant": spec.variant, "panoptes.seed": str(spec.seed)})
    except BaseException:
        stopped = unfinished_run(cfg)
        if stopped is not None:
            _add_segment(stopped, time.perf_counter() - t)
        raise
    if status == "skipped (finished)":
        seconds = sum(_segments(result.run_dir)) or result.seconds
    else:
        seconds = _add_segment(result.run_dir, result.seconds)
        if result.mlflow_run_id:
            import mlflow

            client = mlflow.MlflowClient(tracking_uri=spec.mlflow_uri)
            client.log_param(result.mlflow_run_id, "protocol.compute_rule", spec.compute_rule)
            client.log_metric(result.mlflow_run_id, "train/steps", result.steps)
            client.log_metric(result.mlflow_run_id, "train/minutes", seconds / 60)
    from panoptes.report.ledger import sha256_file

    return {"status": status, "checkpoint": str(result.checkpoint), "steps": result.steps, "minutes": seconds / 60,
            "mlflow_run_id": result.mlflow_run_id, "checkpoint_sha256": sha256_file(result.checkpoint),
            "held_out_action_error": result.metrics.get(HELD_OUT_METRIC), "batch_size": cfg.data.batch_size,
            "run_dir": str(result.run_dir)}  # fmt: skip


def _segments(run_dir: Path) -> list[float]:
    try:
        return json.loads((Path(run_dir) / "segments.json").read_text())
    except (OSError, json.JSONDecodeError):
        return []


def _add_segment(run_dir: Path, seconds: float) -> float:
    """Append one fit segment's seconds to the run's ledger. -> the run's total seconds."""
    segments = [*_segments(run_dir), seconds]
    (Path(run_dir) / "segments.json").write_text(json.dumps(segments))
    return sum(segments)


def _said(record: dict[str, Any]) -> str:
    train = f"{record['status']}, {record['steps']} steps, {record['minutes']:.1f} min; " if "status" in record else ""
    return train + ", ".join(f"{e['scenario']} {e['score_mean']:.3f}" for e in record["evals"])


def collect_if_missing(args: argparse.Namespace, sim_task: str, data: Path, book=None) -> int | None:
    """Collect the demonstrations (or the rest of them, after a stop) in this process, before any cell:
    every cell trains on them; the stage's minutes go to ``book``'s stage records when given.
    -> an exit code when stopped, else None."""
    from panoptes.data.writer import read_manifest
    from panoptes.sim.collect import CollectConfig, collect

    episodes = read_manifest(data)["episodes"] if (data / "manifest.json").exists() else []
    have = len(episodes)
    if have >= args.episodes:
        return None
    # seeds go on after the highest one kept (two workers may have committed out of order)
    first = 1 + max((int(e.get("info", {}).get("seed", -1)) for e in episodes), default=-1)
    print(f"collecting {args.episodes - have} {sim_task} demonstrations into {data} ({have} there already)")
    task_overrides = {} if args.episode_seconds is None else {"episode_seconds": args.episode_seconds}
    t = time.perf_counter()
    summary = collect(
        CollectConfig(task=sim_task, episodes=args.episodes - have, out=str(data), seed=first, width=args.size,
                      height=args.size, workers=args.workers, task_overrides=task_overrides,
                      action_noise=args.action_noise)
    )  # fmt: skip
    if summary.interrupted:
        print(f"stopped by {signal_name(summary.signum)} during collection: the {summary.committed} completed "
              f"episode(s) are kept in {data}; run the same command again to collect the rest", file=sys.stderr)  # fmt: skip
        return exit_code(summary.signum)
    if book is not None:
        _stage(book, args, "collection", time.perf_counter() - t, task=sim_task, episodes=args.episodes - have,
               first_seed=first, workers=args.workers, size=args.size)  # fmt: skip
    return None


def _stage(book, args: argparse.Namespace, stage: str, seconds: float, **what: Any) -> None:
    from panoptes.report import ledger

    path = book.add_stage(ledger.stage_record(stage, seconds / 60, **what))
    said = ledger.commit_record(path, f"ledger: {args.task} matrix stage {stage}") if args.commit_records else ""
    print(f"{stage}: {seconds / 60:.1f} min, recorded in {path}" + (f" ({said})" if said else ""), flush=True)


def build_caches(args: argparse.Namespace, cells: list[CellSpec], book) -> None:
    """The trained cells' feature caches, built here before any cell trains (whole_body, no_pose and
    no_blink share the 21 cameras' cache; neck, head and top_down have their own), each build's minutes
    a stage record. A cache already built is found and reused by its cell, so this costs seconds then;
    without it, the first cell of each camera set would pay the build inside its run."""
    import lightning.pytorch as pl

    from panoptes.config import load_experiment
    from panoptes.robot.registry import get_robot
    from panoptes.training.fit import system_and_data

    seen: set[str] = set()
    for spec in cells:
        if spec.seed is None or spec.variant in seen:
            continue
        seen.add(spec.variant)
        cfg = load_experiment(spec.experiment, list(spec.overrides), profiles=[spec.profile] if spec.profile else [])
        if not cfg.data.feature_cache:
            continue
        pl.seed_everything(cfg.train.seed, workers=True, verbose=False)  # as training does: the same encoder
        system, datamodule = system_and_data(cfg, get_robot(cfg.robot))
        t = time.perf_counter()
        datamodule.setup("fit")
        seconds, cache = time.perf_counter() - t, datamodule.feature_cache
        if cache.built:
            built = set(cache.built)
            steps = sum(e.length for e in cache.episodes if e.episode_id in built)
            _stage(book, args, "feature-cache", seconds, variant=spec.variant, cameras=len(datamodule.camera_names),
                   encoder=cfg.encoder.name, episodes_built=len(cache.built), episodes_reused=len(cache.reused),
                   steps=steps, images_per_s=round(steps * len(datamodule.camera_names) / seconds, 1))  # fmt: skip
        else:
            print(f"feature cache of {spec.variant}: all {len(cache.reused)} episodes there already ({cache.path})")
        del system, datamodule


def _caches_or_stop(args: argparse.Namespace, cells: list[CellSpec], book) -> int | None:
    try:
        with handle_signals():
            build_caches(args, cells, book)
    except KeyboardInterrupt as e:
        signum = getattr(e, "signum", signal.SIGINT)
        print(f"stopped by {signal_name(signum)} while building the feature caches: the episodes already encoded "
              "are kept; run the same command again to continue", file=sys.stderr)  # fmt: skip
        return exit_code(signum)
    return None


def build_record(
    result: dict[str, Any], spec: CellSpec, proto: dict[str, Any], demos: dict[str, Any]
) -> dict[str, Any]:
    """A finished cell's ledger record (``panoptes.report.ledger``)."""
    from panoptes.report import ledger

    training = None
    if spec.seed is not None:
        training = {k: result[k] for k in ("steps", "minutes", "status", "checkpoint_sha256", "held_out_action_error",
                                           "batch_size")}  # fmt: skip
    evaluations = {e["scenario"]: {"episodes": e["episodes"], "score_mean": e["score_mean"], "minutes": e["minutes"]}
                   for e in result["evals"]}  # fmt: skip
    demonstrations = _demonstrations(demos) if spec.seed is not None else None  # a reference row trains on none
    return {
        "schema": ledger.SCHEMA, "cell": spec.name, "variant": spec.variant, "seed": spec.seed, "protocol": proto,
        "training": training,
        "machine": ledger.machine(threads=result.get("threads", 0), feature_precision=PINNED_PRECISION,
                                  eval_precision=spec.eval_precision),
        "git": ledger.code_state(Path(__file__).parent), "command": ledger.command_line(),
        "demonstrations": demonstrations, "evaluations": evaluations, "date": ledger.now(),
    }  # fmt: skip


def _demonstrations(demos: dict[str, Any]) -> dict[str, Any]:
    """What a record keeps of the demonstrations' identity (``panoptes.data.identity``)."""
    return {k: demos.get(k) for k in ("task", "count", "seeds", "trajectory_sha256", "images_sha256")}


def results_page(book, eval_root: Path) -> list[Path]:
    """After a cell is recorded: the row videos (``panoptes.report.row_videos``) and the results page
    (``<ledger>.md``, ``.png``, ``.html`` beside the ledger) brought up to date. A failure here is
    reported and leaves the record as it is. -> the files to commit with the record."""
    from panoptes.report import row_videos
    from panoptes.report.ledger import write_ledger_report

    try:
        changed = row_videos.update(book, eval_root)
        page = write_ledger_report(book.root)
    except Exception as e:  # the cell is recorded: a page that could not be made is made by the next cell
        print(f"warning: the results page of {book.root} was not brought up to date ({type(e).__name__}: {e}); "
              f"the record is kept; to retry: panoptes report --ledger {book.root} --videos-from "
              f"{eval_root.parent}", file=sys.stderr)  # fmt: skip
        return []
    return [*changed, *page.values()]


def _in_ledger(record: dict[str, Any], path: Path) -> str:
    m = record["machine"]
    return (f"cell {record['cell']}: in the ledger ({path}; {record['date'][:10]}, {m['cpu']}, commit "
            f"{record['git']['commit'][:8]}): skipped")  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    from panoptes.data.identity import dataset_identity
    from panoptes.lab.matrix import make_engine
    from panoptes.report.ledger import PROTOCOL, Ledger, code_state, commit_record

    args = parse_args(argv)
    code_state(Path(__file__).parent)  # the commit of the code now imported, before any record moves HEAD
    os.environ.setdefault("MUJOCO_GL", "egl")
    sim_task = args.sim_task or args.task
    data = Path(args.data) if args.data else Path("data") / f"ablations-{sim_task}"
    cells = plan(args, sim_task, data)
    known = {c.name for c in cells}
    for flag, names in (("--rerun", args.rerun), ("--only", args.only or [])):
        if unknown := sorted(set(names) - known):
            raise ConfigError(f"{flag} {unknown}: no such cell in this matrix; its cells: {sorted(known)}")
    if args.only:
        cells = [c for c in cells if c.name in args.only]
    book = Ledger(root=ledger_dir(args))
    proto = protocol(args, sim_task)
    if args.pilot:  # before the budget exists: the pilot's record names its own steps
        return pilot(args, sim_task, data, book)
    fresh = book.protocol() is None
    if (said := book.check_protocol(proto)) or fresh:
        if said:
            print(said)
        if args.commit_records:  # the next machine must read the protocol these cells run under
            print(
                f"{book.root / PROTOCOL}: {commit_record(book.root / PROTOCOL, f'ledger: {args.task} matrix protocol')}"
            )
    todo = []
    for c in cells:
        have = None if c.name in args.rerun else book.finished(c.name)
        if have is not None:
            print(_in_ledger(have, book.path(c.name)))
        else:
            todo.append(c)
    if not todo:
        print(f"all {len(cells)} cells are in the ledger {book.root}; next: panoptes report --ledger {book.root}")
        return 0
    demos: dict[str, Any] = {}
    if any(c.seed is not None for c in todo):  # the reference rows need no demonstrations
        stopped = collect_if_missing(args, sim_task, data, book)
        if stopped is not None:
            return stopped
        demos = dataset_identity(data)
        print(f"demonstrations: {demos['count']} {demos['task']} episodes, trajectories "
              f"{demos['trajectory_sha256'][:12]}, images {demos['images_sha256'][:12]}")  # fmt: skip
    for r in book.records():
        if demos and (r["demonstrations"] or {}).get("trajectory_sha256") not in (None, demos["trajectory_sha256"]):
            print(f"warning: cell {r['cell']} of the ledger was trained on demonstrations with another trajectory hash "
                  f"({r['demonstrations']['trajectory_sha256'][:12]}); the report shows each cell's", file=sys.stderr)  # fmt: skip
    if args.engine == "local":  # on Ray the cells build their caches where they run
        if (stopped := _caches_or_stop(args, todo, book)) is not None:
            return stopped
    engine = make_engine(args.engine, address=args.address, parallel=args.parallel, cpus=args.cell_cpus,
                         gpus=args.cell_gpus)  # fmt: skip
    print(f"{len(todo)} of {len(cells)} cells to run on {engine.describe()}; training rule: {cells[-1].compute_rule}"
          + ("" if args.minutes is not None else f", from {args.steps_from}"))  # fmt: skip
    by_name = {c.name: c for c in todo}
    t0, records = time.perf_counter(), []
    try:
        with handle_signals():  # SIGINT and SIGTERM alike stop the matrix with what was kept
            for result in engine.run(run_cell, todo):
                records.append(result)
                path = book.write(build_record(result, by_name[result["cell"]], proto, demos))
                more = results_page(book, Path(by_name[result["cell"]].out) / "eval")
                said = (
                    commit_record(path, f"ledger: {args.task} matrix cell {result['cell']}", *more)
                    if args.commit_records
                    else ""
                )
                print(f"cell {result['cell']}: {_said(result)}; recorded in {path}" + (f" ({said})" if said else ""),
                      flush=True)  # fmt: skip
    except KeyboardInterrupt as e:  # signals.Interrupted is one; a cell stopped mid-fit names what it kept
        signum = getattr(e, "signum", signal.SIGINT)
        kept = "".join(f"\n  kept: {k}" for k in getattr(e, "kept", []))
        print(f"stopped by {signal_name(signum)}: {len(records)} of {len(todo)} cells finished and are in the ledger, "
              f"a cell in training kept its last resume point{kept}\nrun the same command again to continue",
              file=sys.stderr)  # fmt: skip
        return exit_code(signum)
    counts = {s: sum(r.get("status") == s for r in records) for s in ("skipped (finished)", "resumed", "trained")}
    print(
        f"\n{len(records)} cells in {(time.perf_counter() - t0) / 60:.1f} min: "
        + ", ".join(f"{n} {s}" for s, n in counts.items())
    )
    print(f"next: panoptes report --ledger {book.root}")
    return 0


def choose_budget(history: list[dict[str, Any]], scenario: str = "nominal") -> dict[str, Any]:
    """The smallest budget after which the closed-loop score stops rising: the first whose mean is within
    one standard error (of the best budget's episodes) of the best mean. -> the choice and the rule."""
    import numpy as np

    points = sorted(((h["step"], [e["score"] for e in h["episodes"][scenario]]) for h in history), key=lambda p: p[0])
    if not points:
        raise ConfigError("the pilot has no closed-loop evaluation to choose a budget from")
    means = [float(np.mean(s)) for _, s in points]
    best = int(np.argmax(means))
    best_scores = points[best][1]
    se = float(np.std(best_scores, ddof=1) / np.sqrt(len(best_scores))) if len(best_scores) > 1 else 0.0
    chosen = next(step for (step, _), m in zip(points, means) if m >= means[best] - se)
    return {"steps": chosen, "rule": "the smallest budget whose mean score is within one standard error of the best",
            "best_steps": points[best][0], "best_mean": means[best], "best_se": se,
            "curve": [{"steps": st, "mean": m, "n": len(sc)} for (st, sc), m in zip(points, means)]}  # fmt: skip


def pilot(args: argparse.Namespace, sim_task: str, data: Path, book) -> int:
    """The training-budget pilot: whole_body, seed 0, closed-loop evaluations on their own seeds (not the
    matrix's evaluation seeds) every ``--pilot-every`` steps; the curve and the chosen budget go to
    ``<ledger>/pilot.json``. The one tuning the protocol allows, and only on whole_body."""
    from panoptes.config import load_experiment
    from panoptes.data.identity import dataset_identity
    from panoptes.report import ledger

    stopped = collect_if_missing(args, sim_task, data, book)
    if stopped is not None:
        return stopped
    demos = dataset_identity(data)
    pilot_args = argparse.Namespace(**{**vars(args), "steps": args.pilot_steps, "minutes": None,
                                       "variants": ["whole_body"], "seeds": [0]})  # fmt: skip
    (spec,) = [c for c in plan(pilot_args, sim_task, data) if c.seed is not None]
    overrides = [*spec.overrides, "closed_loop.enabled=true", f"closed_loop.every_n_steps={args.pilot_every}",
                 f"closed_loop.episodes={args.pilot_episodes}", "closed_loop.scenarios=[nominal]",
                 f"closed_loop.size={args.size}", f"tracking.experiment=panoptes-ablations-{args.task}-pilot"]  # fmt: skip
    if args.episode_seconds is not None:
        overrides.append(f"closed_loop.task_overrides={{episode_seconds: {args.episode_seconds}}}")
    cfg = load_experiment(spec.experiment, overrides, profiles=[spec.profile] if spec.profile else [])
    if (stopped := _caches_or_stop(args, [spec], book)) is not None:
        return stopped
    print(f"budget pilot: whole_body seed 0, {args.pilot_steps} steps, {args.pilot_episodes} nominal episodes "
          f"every {args.pilot_every} steps (closed-loop seeds {cfg.closed_loop.seed}+k)")  # fmt: skip
    t = time.perf_counter()
    with handle_signals():
        try:
            result = train_or_reuse(cfg, tags={"panoptes.variant": "whole_body", "panoptes.seed": "0",
                                               "panoptes.pilot": "true"})  # fmt: skip
        except KeyboardInterrupt as e:
            signum = getattr(e, "signum", signal.SIGINT)
            print(f"stopped by {signal_name(signum)}: the pilot kept its resume point; run the same command again",
                  file=sys.stderr)  # fmt: skip
            return exit_code(signum)
    history = json.loads((Path(result.run_dir) / "closed_loop.json").read_text())["history"]
    choice = choose_budget(history)
    import torch

    proto = {k: v for k, v in protocol(args, sim_task).items() if k != "compute_rule"}
    out = {"schema": "panoptes.matrix-pilot/1", "variant": "whole_body", "seed": 0, "protocol": proto,
           "pilot": {"every": args.pilot_every, "steps": args.pilot_steps, "episodes": args.pilot_episodes,
                     "closed_loop_seed": cfg.closed_loop.seed},
           "history": [{"step": h["step"], "episodes": h["episodes"], "seconds": h["seconds"]} for h in history],
           "choice": choice, "minutes": (time.perf_counter() - t) / 60,
           "machine": ledger.machine(threads=torch.get_num_threads(), feature_precision=PINNED_PRECISION,
                                     eval_precision=PINNED_PRECISION),
           "git": ledger.code_state(Path(__file__).parent), "command": ledger.command_line(),
           "demonstrations": _demonstrations(demos),
           "checkpoint_sha256": ledger.sha256_file(result.checkpoint), "date": ledger.now()}  # fmt: skip
    path = book.root / "pilot.json"
    ledger.write_json(path, out)
    for p in choice["curve"]:
        print(f"  {p['steps']:>6} steps: {p['mean']:.3f} (n={p['n']})")
    print(f"chosen budget: {choice['steps']} steps ({choice['rule']}); written to {path}")
    if args.commit_records:
        print(ledger.commit_record(path, f"ledger: {args.task} matrix budget pilot"))
    return 0


if __name__ == "__main__":
    from panoptes.guard import run_guarded

    sys.exit(run_guarded(main))
