"""``make ablations`` end to end at toy size: collect, train two variants under a profile with a time
budget, evaluate them beside the reference rows, and ``panoptes report`` turns the MLflow runs into the
Markdown table and the bar chart."""

from __future__ import annotations

import mlflow

from panoptes import ablations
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
        "--workers", "1", "--minutes", "2", "--profile", str(profile), "--mlflow-uri", uri,
        "--data", str(tmp_path / "data"), "--out", str(tmp_path / "out"),
    ]  # fmt: skip
    assert ablations.main(argv) == 0

    client = mlflow.MlflowClient(tracking_uri=uri)
    trained = client.search_runs([client.get_experiment_by_name("panoptes-ablations-sweep").experiment_id])
    assert sorted(r.data.tags["panoptes.variant"] for r in trained) == ["top_down", "whole_body"]
    assert {r.data.params["train.max_minutes"] for r in trained} == {"2.0"}
    assert all(r.data.tags["panoptes.task"] == "sweep-easy" for r in trained)  # the CPU default scene

    n_evals = len(client.search_runs([client.get_experiment_by_name("panoptes-eval").experiment_id]))

    # Run again: every finished cell and evaluation is found on disk, skipped and said so.
    capsys.readouterr()
    assert ablations.main(argv) == 0
    out = capsys.readouterr().out
    assert out.count("training already finished in") == 2 and out.count("(skipped)") == 2 + 4
    # A cell that stopped half-way (no summary yet) resumes in its own folder and MLflow run.
    (whole_body,) = (tmp_path / "out" / "runs" / "whole_body").iterdir()
    (whole_body / "summary.json").unlink()
    assert ablations.main(argv) == 0
    out = capsys.readouterr().out
    assert f"resuming the half-trained run {whole_body}" in out and (whole_body / "summary.json").exists()
    assert len(client.search_runs([client.get_experiment_by_name("panoptes-ablations-sweep").experiment_id])) == 2
    assert len(client.search_runs([client.get_experiment_by_name("panoptes-eval").experiment_id])) == n_evals

    written = write_report(uri, "panoptes-eval", tmp_path / "report")
    md = written["markdown"].read_text()
    rows = [ln.split("|")[1].strip() for ln in md.splitlines() if ln.startswith("| ") and "variant" not in ln]
    assert rows[0] == "expert (upper bound)" and rows[-1] == "do-nothing (lower bound)"
    assert sorted(rows[1:-1]) == ["top_down", "whole_body"]
    assert written["sweep-easy"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
