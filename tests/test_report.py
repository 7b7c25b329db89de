"""``panoptes report``: MLflow evaluation runs -> Markdown table (mean and t interval) + PNG."""

import json
import subprocess
import sys
import textwrap

import numpy as np
from scipy import stats

from panoptes.report.render import write_report
from panoptes.report.results import read_runs, table
from panoptes.sim.evaluate import log_to_mlflow


def fake_result(variant, scenario, score, seed):
    return {
        "task": "sweep", "scenario": scenario, "variant": variant, "policy": variant, "blink_mode": "mask",
        "score_mean": score, "score_std": 0.0, "success_rate": float(score > 0.9),
        "episodes": [{"score": score}], "config": {"episodes": 1, "seed": seed, "width": 32, "height": 32},
    }  # fmt: skip


def test_report_table_and_chart(tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    rows = {
        ("expert", "nominal"): [1.0, 0.9],
        ("do-nothing", "nominal"): [0.0, 0.0],
        ("whole-body", "nominal"): [0.8, 0.6],
        ("whole-body", "camera-dropout"): [0.7, 0.5],
        ("top-down", "nominal"): [0.4, 0.2],
    }
    for (variant, scenario), scores in rows.items():
        for seed, s in enumerate(scores):
            log_to_mlflow(fake_result(variant, scenario, s, seed), uri, "eval-test")
    runs = read_runs(uri, "eval-test")
    assert len(runs) == 10
    cells = table(runs)
    c = cells[("sweep", "whole-body", "nominal")]
    assert c.n == 2 and np.isclose(c.mean, 0.7) and np.isclose(c.std, 0.1)
    written = write_report(uri, "eval-test", tmp_path / "report")
    md = written["markdown"].read_text()
    lines = [ln for ln in md.splitlines() if ln.startswith("|")]
    assert lines[0] == "| variant | nominal | camera-dropout | training: steps, minutes (per run) |"
    # runs without training seeds pool their episodes: a t interval (1 df) over the two scores
    half = 100 * stats.t.ppf(0.975, 1) * np.std([1.0, 0.9], ddof=1) / np.sqrt(2)
    assert lines[2].startswith(f"| expert (upper bound) | 95.0 [{95 - half:.1f}, 100.0] (n=2×1; pooled)")
    assert lines[-1].startswith("| do-nothing (lower bound) | 0.0 [0.0, 0.0] (n=2×1; pooled) | – |")
    assert "| whole-body | 70.0 [0.0, 100.0] (n=2×1; pooled) | 60.0 [0.0, 100.0] (n=2×1; pooled) | – |" in md
    png = written["sweep"]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000


def test_a_rerun_of_the_same_training_seed_replaces_the_older_evaluation(tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    for train_seed, score in (("0", 0.2), ("1", 0.4), ("0", 0.6)):  # seed 0 evaluated twice: 0.6 is newer
        result = fake_result("whole-body", "nominal", score, 100_000)
        result["config"]["tags"] = {"panoptes.train_seed": train_seed}
        log_to_mlflow(result, uri, "eval-test")
    runs = read_runs(uri, "eval-test")
    assert sorted(r.train_seed for r in runs) == ["0", "0", "1"]
    c = table(runs)[("sweep", "whole-body", "nominal")]
    assert c.n == 2 and np.isclose(c.mean, 0.5)


def test_evaluations_that_log_to_a_new_store_at_once_all_land(tmp_path):
    # each process creates the tables and the experiment only under open_store's lock
    code = textwrap.dedent(
        """
        import json, sys
        from panoptes.sim.evaluate import log_to_mlflow
        log_to_mlflow(json.loads(sys.argv[2]), sys.argv[1], "race")
        """
    )
    uri = f"sqlite:///{tmp_path}/new/mlflow.db"
    results = [json.dumps(fake_result("whole-body", "nominal", 0.5, seed)) for seed in range(3)]
    procs = [subprocess.Popen([sys.executable, "-c", code, uri, r], stderr=subprocess.PIPE, text=True) for r in results]
    errors = [p.communicate(timeout=180)[1] for p in procs]
    assert [p.returncode for p in procs] == [0, 0, 0], errors
    assert sorted(r.seed for r in read_runs(uri, "race")) == ["0", "1", "2"]
