"""``make ablations`` end to end at toy size: collect, train two variants under a profile with a time
budget, evaluate them beside the reference rows, and ``panoptes report`` turns the MLflow runs into the
Markdown table and the bar chart."""

from __future__ import annotations

import json

import mlflow
import pytest

from panoptes.lab import ablations
from panoptes.report.ledger import Ledger, write_ledger_report
from panoptes.report.render import write_report

TINY_PROFILE = """\
encoder: {name: tiny-cnn, weights: random}
policy: {n_layers: 1, d_model: 32, n_heads: 2, d_ff: 64, image_dim: 16, dropout: 0.0}
diffusion: {inference_steps: 2}
optim: {warmup_steps: 1}
data: {batch_size: 4, num_workers: 0, feature_cache: true}
train: {max_epochs: 1, max_steps: 3, limit_val_batches: 0, accelerator: cpu}
"""


def test_ablations_train_evaluate_and_report(tmp_path, capsys):
    profile = tmp_path / "tiny.yaml"
    profile.write_text(TINY_PROFILE)
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    argv = [
        "--task", "sweep", "--variants", "whole_body", "top_down", "--seeds", "3", "--episodes", "2",
        "--eval-episodes", "1", "--scenarios", "nominal", "--size", "32", "--episode-seconds", "1.5",
        "--workers", "1", "--steps", "3", "--profile", str(profile), "--mlflow-uri", uri, "--sim-task", "sweep-easy",
        "--data", str(tmp_path / "data"), "--out", str(tmp_path / "out"), "--engine", "local",
        "--ledger", str(tmp_path / "ledger"),
    ]  # fmt: skip
    assert ablations.main(argv) == 0
    cells = ["whole_body/seed3", "top_down/seed3", "expert", "do-nothing"]
    book = Ledger(root=tmp_path / "ledger")
    records = {r["cell"]: r for r in book.records()}
    assert sorted(records) == sorted(cells)
    r = records["whole_body/seed3"]
    assert r["training"]["steps"] == 3 and len(r["training"]["checkpoint_sha256"]) == 64
    assert r["machine"]["feature_precision"] == "fp32" and r["machine"]["eval_precision"] == "fp32"
    assert r["demonstrations"]["count"] == 2 and r["demonstrations"]["seeds"] == [0, 1]
    assert (
        r["evaluations"]["nominal"]["episodes"][0]["seed"] == 100000
        and r["protocol"]["compute_rule"] == "equal steps (3)"
    )
    assert records["expert"]["training"] is None
    # the one-off stages are stage records: the collection, and one feature cache per camera set, built
    # before the cells (each training found its cache: no other cache folder was made)
    stages = book.stages()
    assert [(s["stage"], s.get("variant")) for s in stages] == [
        ("collection", None), ("feature-cache", "whole_body"), ("feature-cache", "top_down")
    ]  # fmt: skip
    assert stages[0]["episodes"] == 2 and stages[1]["episodes_built"] == 2 and stages[1]["cameras"] == 21
    assert all(s["minutes"] >= 0 and s["machine"]["cpu"] for s in stages)
    assert len([d for d in (tmp_path / "data" / "features").iterdir() if d.is_dir()]) == 2

    client = mlflow.MlflowClient(tracking_uri=uri)
    trained = client.search_runs([client.get_experiment_by_name("panoptes-ablations-sweep").experiment_id])
    assert sorted(r.data.tags["panoptes.variant"] for r in trained) == ["top_down", "whole_body"]
    # equal steps: the budget is the step count, the profile's epoch cap lifted; steps and minutes recorded
    assert {r.data.params["train.max_steps"] for r in trained} == {"3"}
    assert {r.data.params["train.max_epochs"] for r in trained} == {str(ablations.NO_EPOCH_CAP)}
    assert {r.data.params["protocol.compute_rule"] for r in trained} == {"equal steps (3)"}
    assert all(r.data.metrics["train/steps"] == 3 and r.data.metrics["train/minutes"] > 0 for r in trained)
    assert all(r.data.tags["panoptes.task"] == "sweep-easy" for r in trained)
    evals = client.search_runs([client.get_experiment_by_name("panoptes-eval").experiment_id])
    assert {r.data.params["seed"] for r in evals} == {"100000"}  # every cell on the same evaluation seeds
    ids = {r.info.run_id for r in trained}  # each evaluation names its training run; reference rows none
    assert {r.data.tags.get("panoptes.train_run") for r in evals} == {None, *ids}
    n_evals = len(evals)
    # with each cell, the row videos and the results page beside the ledger are brought up to date
    index = json.loads((tmp_path / "ledger" / "videos" / "index.json").read_text())["rows"]
    assert sorted(index) == ["do-nothing", "expert", "top_down", "whole_body"]
    assert all("bytes" in e and e["bytes"] < 1_000_000 for row in index.values() for e in row.values())
    assert index["whole_body"]["best"]["source"] == "the cell's evaluation"
    page = (tmp_path / "ledger.md").read_text()
    assert "whole_body-best.mp4" in page and (tmp_path / "ledger.html").exists() and (tmp_path / "ledger.png").exists()

    # Run again: every cell is in the ledger, skipped and said so, before anything is collected.
    capsys.readouterr()
    assert ablations.main(argv) == 0
    out = capsys.readouterr().out
    assert out.count(": skipped") == 4 and "all 4 cells are in the ledger" in out and "collecting" not in out
    assert len(book.stages()) == 3  # nothing was collected or built again

    # --rerun: the cells run again; their finished training and evaluations are found on disk and reused.
    argv += ["--rerun", *cells]
    assert ablations.main(argv) == 0
    out = capsys.readouterr().out
    assert out.count("training already finished in") == 2 and out.count("(skipped)") == 2 + 4
    assert "4 cells" in out and "2 skipped (finished), 0 resumed, 0 trained" in out
    # A cell that stopped half-way (no summary yet) resumes in its own folder and MLflow run.
    (whole_body,) = (tmp_path / "out" / "runs" / "whole_body").iterdir()
    (whole_body / "summary.json").unlink()
    argv = [*argv[: argv.index("--rerun")], "--rerun", "whole_body/seed3"]
    assert ablations.main(argv) == 0
    out = capsys.readouterr().out
    assert f"resuming the half-trained run {whole_body}" in out and (whole_body / "summary.json").exists()
    assert "0 skipped (finished), 1 resumed, 0 trained" in out and out.count(": skipped") == 3
    assert len(client.search_runs([client.get_experiment_by_name("panoptes-ablations-sweep").experiment_id])) == 2
    assert len(client.search_runs([client.get_experiment_by_name("panoptes-eval").experiment_id])) == n_evals

    written = write_report(uri, "panoptes-eval", tmp_path / "report")
    md = written["markdown"].read_text()
    scores, paired = md.split("Paired difference from whole_body")
    rows = [ln.split("|")[1].strip() for ln in scores.splitlines() if ln.startswith("| ") and "variant" not in ln]
    assert rows[0] == "expert (upper bound)" and rows[-1] == "do-nothing (lower bound)"
    assert sorted(rows[1:-1]) == ["top_down", "whole_body"]
    assert " 3 steps, " in scores and "| top_down | " in paired and "(1 vs 1 runs, 1 seeds)" in paired
    assert written["sweep-easy"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    # The table from the ledger alone, with no MLflow store and no run folder: the same rows.
    import shutil

    for folder in ("out", "data"):
        shutil.rmtree(tmp_path / folder)
    (tmp_path / "mlflow.db").unlink()
    from_ledger = write_ledger_report(tmp_path / "ledger", tmp_path / "ledger-report")["markdown"].read_text()
    assert (
        "| top_down | " in from_ledger and "expert (upper bound)" in from_ledger and "whole_body/seed3" in from_ledger
    )
    assert "## One-off stages, per machine" in from_ledger and "| feature-cache | variant top_down" in from_ledger
    # ... and a fresh checkout with the ledger and nothing else skips every cell.
    assert ablations.main(argv[: argv.index("--rerun")]) == 0
    assert capsys.readouterr().out.count(": skipped") == 4 and not (tmp_path / "data").exists()


def test_the_default_protocol(tmp_path):
    args = ablations.parse_args(["--ledger", str(tmp_path)])  # a ledger without a pilot: the default budget
    assert args.seeds == [0, 1, 2] and args.eval_episodes == 10 and args.scenarios == ["nominal", "camera-dropout"]
    assert args.engine == "ray" and args.parallel == 1 and args.minutes is None
    cells = ablations.plan(args, "sweep", ablations.Path("data/x"))
    trained = [c for c in cells if c.seed is not None]
    assert len(trained) == 7 * 3 and [c.variant for c in cells[:2]] == ["expert", "do-nothing"]
    # seed by seed: every row's first run comes before any row's second
    assert [c.seed for c in trained] == [0] * 7 + [1] * 7 + [2] * 7 and trained[0].variant == "whole_body"
    assert {c.sim_task for c in cells} == {"sweep"} and {c.eval_seed for c in cells} == {100_000}
    assert all(f"train.max_steps={ablations.DEFAULT_STEPS}" in c.overrides for c in trained)
    assert all(c.mlflow_uri.startswith("sqlite:////") for c in cells)  # absolute: a worker may run elsewhere


def test_a_stopped_collection_continues_with_the_next_seeds(tmp_path, capsys):
    from panoptes.data.writer import read_manifest

    data = tmp_path / "data"
    argv = ["--episodes", "1", "--size", "32", "--episode-seconds", "1.0", "--workers", "1"]
    assert ablations.collect_if_missing(ablations.parse_args(argv), "sweep-easy", data) is None
    argv[1] = "2"  # as if the first run had been stopped after one of two episodes
    assert ablations.collect_if_missing(ablations.parse_args(argv), "sweep-easy", data) is None
    assert "collecting 1 sweep-easy demonstrations into" in capsys.readouterr().out.splitlines()[-1]
    assert [e["info"]["seed"] for e in read_manifest(data)["episodes"]] == [0, 1]
    assert ablations.collect_if_missing(ablations.parse_args(argv), "sweep-easy", data) is None  # nothing to do


def test_the_budget_defaults_to_the_pilots_choice(tmp_path):
    (tmp_path / "pilot.json").write_text('{"choice": {"steps": 1200}}')
    args = ablations.parse_args(["--ledger", str(tmp_path)])
    assert args.steps == 1200 and "budget pilot" in args.steps_from
    assert ablations.parse_args(["--ledger", str(tmp_path), "--steps", "50"]).steps == 50
    (tmp_path / "pilot.json").write_text("{}")
    with pytest.raises(ablations.ConfigError, match="pilot.json: no readable choice.steps"):
        ablations.parse_args(["--ledger", str(tmp_path)])
