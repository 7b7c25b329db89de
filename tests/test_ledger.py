"""The matrix's results ledger: records are checked on read, a broken one is refused naming its file,
and ``panoptes report --ledger`` builds the table from the records alone."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from panoptes.report.ledger import SCHEMA, Ledger, LedgerError, write_ledger_report

PROTOCOL = {"task": "sweep", "sim_task": "sweep", "compute_rule": "equal steps (2400)"}


def record(variant, seed, scores, *, first_seed=100_000, scenario="nominal"):
    training = None if seed is None else {"steps": 2400, "minutes": 12.5, "checkpoint_sha256": "0" * 64,
                                          "held_out_action_error": 0.04, "status": "trained"}  # fmt: skip
    return {
        "schema": SCHEMA, "cell": variant if seed is None else f"{variant}/seed{seed}", "variant": variant,
        "seed": seed, "protocol": PROTOCOL, "training": training,
        "machine": {"cpu": "Test CPU", "amx_bf16": False, "cores": 2, "threads": 2, "feature_precision": "fp32",
                    "eval_precision": "fp32", "torch": "2.x"},
        "git": {"commit": "a" * 40, "dirty": False}, "command": "python -m panoptes.lab.ablations",
        "demonstrations": {"task": "sweep", "count": 64, "seeds": list(range(64)), "trajectory_sha256": "b" * 64},
        "evaluations": {scenario: {"episodes": [{"seed": first_seed + k, "score": s} for k, s in enumerate(scores)]}},
        "date": "2026-12-18T00:00:00Z",
    }  # fmt: skip


def test_the_table_from_constructed_records_has_the_known_means_and_differences(tmp_path):
    book = Ledger(root=tmp_path)
    book.check_protocol(PROTOCOL)
    for seed in range(3):  # no spread at all: every interval has zero width
        book.write(record("whole_body", seed, [1.0] * 10))
        book.write(record("top_down", seed, [0.5] * 10))
    book.write(record("expert", None, [0.8] * 10))
    md = write_ledger_report(tmp_path, tmp_path / "out")["markdown"].read_text()
    assert "| whole_body | 100.0 [100.0, 100.0] (n=3×10)" in md
    assert "| top_down | 50.0 [50.0, 50.0] (n=3×10)" in md
    assert "| top_down | -50.0 [-50.0, -50.0]" in md  # the paired difference
    assert "| top_down/seed2 | 2026-12-18 | Test CPU | no | 2 | fp32 / fp32 |" in md  # provenance


def test_a_record_missing_a_field_is_refused_with_one_line_naming_the_file(tmp_path):
    book = Ledger(root=tmp_path)
    good = record("whole_body", 0, [1.0, 0.5])
    book.write(good)
    bad = dict(good, cell="whole_body/seed1")
    del bad["machine"]
    path = book.path("whole_body/seed1")
    path.write_text(json.dumps(bad))
    with pytest.raises(LedgerError, match="whole_body-seed1.json: the record has no machine"):
        book.records()
    proc = subprocess.run([sys.executable, "-m", "panoptes.cli.main", "report", "--ledger", str(tmp_path), "--out",
                           str(tmp_path / "out")], capture_output=True, text=True)  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) <= 2 and str(path) in lines[0] and "Traceback" not in proc.stderr


def test_a_ledger_of_another_protocol_is_refused_naming_what_differs(tmp_path):
    book = Ledger(root=tmp_path)
    book.check_protocol(PROTOCOL)
    book.check_protocol(dict(PROTOCOL))  # the same: fine
    book.write(record("whole_body", 0, [1.0, 0.5]))  # a trained cell binds the training settings too
    with pytest.raises(LedgerError, match=r"compute_rule: ledger 'equal steps \(2400\)', now 'equal steps \(4800\)'"):
        book.check_protocol({**PROTOCOL, "compute_rule": "equal steps (4800)"})


def test_the_budget_is_the_smallest_within_one_standard_error_of_the_best():
    from panoptes.lab.ablations import choose_budget

    def point(step, scores):
        return {"step": step, "episodes": {"nominal": [{"seed": k, "score": s} for k, s in enumerate(scores)]}}

    history = [point(1200, [0.2] * 10), point(2400, [0.6, 0.7] * 5), point(3600, [0.7, 0.6, 0.6, 0.7, 0.65] * 2),
               point(4800, [0.9, 0.46] * 5)]  # fmt: skip
    choice = choose_budget(history)
    assert choice["best_steps"] == 4800 and choice["steps"] == 2400  # 0.65 is within one SE of 0.68
    assert [p["steps"] for p in choice["curve"]] == [1200, 2400, 3600, 4800]


def test_the_training_settings_bind_only_once_a_trained_cell_is_recorded(tmp_path):
    """The reference rows train nothing: they may be recorded before the budget pilot chose the budget."""
    book = Ledger(root=tmp_path)
    book.check_protocol(PROTOCOL)
    book.write(record("expert", None, [0.8, 0.7]))
    said = book.check_protocol({**PROTOCOL, "compute_rule": "equal steps (3600)"})
    assert "no trained cell yet" in said and book.protocol()["compute_rule"] == "equal steps (3600)"
    book.write(record("whole_body", 0, [1.0, 0.5]))
    with pytest.raises(LedgerError, match="compute_rule"):
        book.check_protocol({**PROTOCOL, "compute_rule": "equal steps (2400)"})
    with pytest.raises(LedgerError, match="sim_task"):  # the shared settings bind from the start
        Ledger(root=tmp_path / "other").check_protocol(PROTOCOL) or Ledger(root=tmp_path / "other").check_protocol(
            {**PROTOCOL, "sim_task": "sweep-easy"}
        )


def test_stage_records_append_and_a_broken_line_is_refused_by_file_and_line(tmp_path):
    from panoptes.report.ledger import stage_record

    book = Ledger(root=tmp_path)
    book.add_stage(stage_record("collection", 12.345, task="sweep", episodes=64))
    book.add_stage(stage_record("feature-cache", 20.0, variant="whole_body", cameras=21))
    stages = book.stages()
    assert [(s["stage"], s["minutes"]) for s in stages] == [("collection", 12.35), ("feature-cache", 20.0)]
    assert stages[0]["episodes"] == 64 and stages[1]["machine"]["threads"] >= 1 and stages[1]["git"]["commit"]
    with book.stages_path.open("a") as f:
        f.write('{"stage": "collection"}\n')
    with pytest.raises(LedgerError, match=r"stages.jsonl:3: the stage record has no schema, minutes"):
        book.stages()
    with pytest.raises(ValueError, match="needs"):
        book.add_stage({"stage": "x"})


def test_a_record_names_the_code_that_ran_not_the_commit_the_driver_made_since(tmp_path):
    from panoptes.report.ledger import _CODE_STATE, code_state, commit_record, git_state

    def git(*args):
        subprocess.run(["git", "-C", str(tmp_path), *args], check=True, capture_output=True)

    git("init", "-q")
    git("config", "user.email", "t@example.org")
    git("config", "user.name", "t")
    (tmp_path / "code.py").write_text("x = 1\n")
    git("add", "code.py")
    git("commit", "-q", "-m", "code")
    started = git_state(tmp_path)
    _CODE_STATE.pop(str(tmp_path.resolve()), None)
    assert code_state(tmp_path) == started
    cell = tmp_path / "cells" / "a-seed0.json"
    cell.parent.mkdir()
    cell.write_text("{}\n")
    assert commit_record(cell, "ledger: a/seed0") == "committed"
    assert git_state(tmp_path)["commit"] != started["commit"]  # HEAD moved with the record
    assert code_state(tmp_path) == started  # the code did not


def test_the_cost_section_sums_the_records_own_minutes(tmp_path):
    from panoptes.report.ledger import cost_table

    records = []
    for seed in range(2):
        r = record("whole_body", seed, [1.0] * 10)  # 12.5 min of training
        r["evaluations"]["nominal"]["minutes"] = 5.0  # 10 episodes: 30 s each
        records.append(r)
    ref = record("expert", None, [0.8] * 10)
    ref["evaluations"]["nominal"]["minutes"] = 2.0
    records.append(ref)
    table = cost_table(records, [{"minutes": 4.0}])
    assert "| whole_body | Test CPU | 2 | 25.0 | 10.0 | 30.0 | 35.0 |" in table
    assert "| expert | Test CPU | 1 | 0.0 | 2.0 | 12.0 | 2.0 |" in table
    assert "Cells: 37 min (0.6 h) over 3 records" in table
    assert "seed 0: 18 min, seed 1: 18 min; the reference rows: 2 min" in table
    assert "4 min over 1 record (" in table
