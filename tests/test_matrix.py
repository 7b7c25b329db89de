"""The matrix engines: the same toy matrix through Ray (local, one CPU) as the default suite runs
through the local engine in tests/test_ablations.py; and the engine choices' errors."""

from __future__ import annotations

import mlflow
import pytest
from tests.test_ablations import TINY_PROFILE

from panoptes.lab import ablations
from panoptes.lab.matrix import LocalEngine, RayEngine, make_engine


def test_engine_choices_and_their_errors(monkeypatch):
    assert isinstance(make_engine("local"), LocalEngine)
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    assert (
        "a local Ray (2 cell(s) at once), 1 CPU(s) and 0 GPU(s) per cell"
        in make_engine("ray", parallel=2, cpus=1).describe()
    )
    monkeypatch.setenv("RAY_ADDRESS", "ray://head:10001")
    assert RayEngine(gpus=1).describe().startswith("the Ray cluster at ray://head:10001, 2 CPU(s) and 1 GPU(s)")
    with pytest.raises(ValueError, match="--address .* needs --engine ray"):
        make_engine("local", address="ray://head:10001")
    with pytest.raises(ValueError, match="known: \\['local', 'ray'\\]"):
        make_engine("slurm")
    with pytest.raises(ValueError, match="--parallel must be >= 1"):
        RayEngine(parallel=0)


@pytest.mark.slow
def test_the_toy_matrix_through_a_local_ray(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    profile = tmp_path / "tiny.yaml"
    profile.write_text(TINY_PROFILE)
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    argv = [
        "--task", "sweep", "--variants", "whole_body", "top_down", "--seeds", "0", "--episodes", "2",
        "--eval-episodes", "1", "--scenarios", "nominal", "--size", "32", "--episode-seconds", "1.5",
        "--workers", "1", "--steps", "3", "--profile", str(profile), "--mlflow-uri", uri, "--sim-task", "sweep-easy",
        "--data", str(tmp_path / "data"), "--out", str(tmp_path / "out"), "--engine", "ray", "--cell-cpus", "1",
        "--ledger", str(tmp_path / "ledger"),
    ]  # fmt: skip
    assert ablations.main(argv) == 0
    out = capsys.readouterr().out
    assert (
        "4 of 4 cells to run on a local Ray (1 cell(s) at once)" in out
        and "0 skipped (finished), 0 resumed, 2 trained" in out
    )
    client = mlflow.MlflowClient(tracking_uri=uri)  # every cell, in its Ray worker, logged to the one store
    trained = client.search_runs([client.get_experiment_by_name("panoptes-ablations-sweep").experiment_id])
    assert sorted(r.data.tags["panoptes.variant"] for r in trained) == ["top_down", "whole_body"]
    assert len(client.search_runs([client.get_experiment_by_name("panoptes-eval").experiment_id])) == 4
    argv += ["--rerun", "whole_body/seed0", "top_down/seed0"]
    assert ablations.main(argv) == 0  # again: the Ray workers find the finished cells on disk
    assert "2 skipped (finished), 0 resumed, 0 trained" in capsys.readouterr().out
