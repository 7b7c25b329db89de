"""Evaluation results read back from MLflow: one row per evaluation run."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass(frozen=True, kw_only=True)
class EvalRun:
    run_id: str
    task: str
    scenario: str
    variant: str
    score: float  # the run's mean episode score (the paper's metric)
    seed: str  # the evaluation seed
    train_seed: str | None = None  # tag panoptes.train_seed (ablation runs): which training run was evaluated
    train_run: str | None = None  # tag panoptes.train_run: the MLflow training run (its steps and minutes)


@dataclass(frozen=True, kw_only=True)
class Cell:
    mean: float
    std: float
    n: int  # evaluation runs (seeds) pooled


def read_runs(uri: str, experiment: str) -> list[EvalRun]:
    import mlflow

    from panoptes.errors import MissingFileError, UserError

    db = Path(uri.removeprefix("sqlite:///")) if uri.startswith("sqlite:///") else None
    if db is not None and not db.is_file():  # MLflow would create an empty store (and its folder) there
        raise MissingFileError(
            f"no MLflow store at {uri} ({db} does not exist)",
            hint="give the store the runs were logged to with --mlflow-uri, e.g. sqlite:///mlflow.db",
        )
    client = mlflow.MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        names = [e.name for e in client.search_experiments()]
        raise UserError(f"no MLflow experiment {experiment!r} at {uri}; experiments there: {names}")
    runs = []
    page = None
    while True:
        batch = client.search_runs(
            [exp.experiment_id],
            filter_string="tags.`panoptes.kind` = 'eval'",
            max_results=1000,
            page_token=page,
            order_by=["attributes.start_time DESC"],
        )
        for r in batch:
            if "score_mean" not in r.data.metrics:
                continue
            t = r.data.tags
            runs.append(
                EvalRun(
                    run_id=r.info.run_id,
                    task=t.get("task", "?"),
                    scenario=t.get("scenario", "?"),
                    variant=t.get("variant", "?"),
                    score=float(r.data.metrics["score_mean"]),
                    seed=r.data.params.get("seed", "?"),
                    train_seed=t.get("panoptes.train_seed"),
                    train_run=t.get("panoptes.train_run"),
                )  # fmt: skip
            )
        page = batch.token
        if not page:
            break
    return runs


def latest(runs: list[EvalRun]) -> list[EvalRun]:
    """Runs come newest first (MLflow's order); an ablation rerun of the same training seed replaces
    the older evaluation instead of counting twice. Runs without a training seed (reference rows,
    ``panoptes sim eval``) all count."""
    kept, seen = [], set()
    for r in runs:
        if r.train_seed is not None:
            key = (r.task, r.variant, r.scenario, r.train_seed)
            if key in seen:
                continue
            seen.add(key)
        kept.append(r)
    return kept


def table(runs: list[EvalRun]) -> dict[tuple[str, str, str], Cell]:
    """(task, variant, scenario) -> mean and spread of the run scores (over seeds), after ``latest``."""
    groups: dict[tuple[str, str, str], list[float]] = {}
    for r in latest(runs):
        groups.setdefault((r.task, r.variant, r.scenario), []).append(r.score)
    return {k: Cell(mean=float(np.mean(v)), std=float(np.std(v)), n=len(v)) for k, v in groups.items()}


@dataclass(kw_only=True)
class RunEpisodes:
    run: EvalRun
    experiment_id: str
    seeds: list[int]  # episode seeds, in episode order
    scores: list[float]
    videos: dict[int, str] = field(default_factory=dict)  # episode index -> artifact path
    train_steps: int | None = None  # the evaluated training run's metrics train/steps and train/minutes
    train_minutes: float | None = None

    def by_seed(self) -> dict[int, float]:
        return dict(zip(self.seeds, self.scores))


_VIDEO = re.compile(r"episode(\d+)_seed-?\d+\.mp4")  # sim.evaluate's episode{k:03d}_seed{seed}.mp4


def read_episodes(uri: str, runs: list[EvalRun]) -> list[RunEpisodes]:
    """Each run's episode scores (metric ``episode_score`` by step), episode seeds and logged videos."""
    import mlflow

    client = mlflow.MlflowClient(tracking_uri=uri)
    out = []
    for r in runs:
        info = client.get_run(r.run_id)
        history = sorted(client.get_metric_history(r.run_id, "episode_score"), key=lambda m: m.step)
        first = int(info.data.params.get("seed", 0))
        videos = {}
        for a in client.list_artifacts(r.run_id):
            if m := _VIDEO.fullmatch(a.path):
                videos[int(m[1])] = a.path
        compute = {}
        if r.train_run:
            m = client.get_run(r.train_run).data.metrics
            compute = {"train_steps": int(m["train/steps"]) if "train/steps" in m else None,
                       "train_minutes": m.get("train/minutes")}  # fmt: skip
        out.append(
            RunEpisodes(
                run=r,
                experiment_id=info.info.experiment_id,
                seeds=[first + m.step for m in history],
                scores=[float(m.value) for m in history],
                videos=videos,
                **compute,
            )  # fmt: skip
        )
    return out
