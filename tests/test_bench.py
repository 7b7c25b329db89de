"""Smoke test of every ``panoptes bench`` subcommand at tiny sizes: each prints valid JSON figure lines
with the median, spread, repeats, machine, threads and configuration, and the baseline where asked.
Real figures come from the commands themselves (docs/benchmarks.md), never from tests."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from panoptes.cli.main import main

EXPERIMENT = str(Path(__file__).resolve().parents[1] / "experiments" / "sweep" / "whole_body.yaml")
TINY = [
    "encoder.name=tiny-cnn",
    "observation.variant=neck",
    "policy.n_layers=1",
    "policy.d_model=32",
    "policy.n_heads=2",
    "policy.d_ff=64",
    "policy.image_dim=16",
    "diffusion.inference_steps=2",
    "data.num_workers=0",
]
KEYS = {"bench", "figure", "unit", "median", "q1", "q3", "min", "max", "repeats", "machine", "threads", "config"}


def figures(capsys, *argv: str) -> list[dict]:
    assert main(["bench", *argv, "--experiment", EXPERIMENT, "--threads", "1", *TINY]) == 0
    lines = [line for line in capsys.readouterr().out.splitlines() if line.strip()]
    records = [json.loads(line) for line in lines]  # every stdout line is one JSON figure
    assert records, "the bench printed no figure"
    for r in records:
        assert KEYS <= set(r), f"missing {KEYS - set(r)} in {r}"
        assert r["bench"] == argv[0] and r["q1"] <= r["median"] <= r["q3"] and r["repeats"] >= 1
        assert r["machine"]["cores"] >= 1 and r["threads"] == 1
    return records


def variants(records: list[dict], figure: str) -> set[str]:
    return {r.get("variant") for r in records if r["figure"] == figure}


def test_bench_inference(capsys):
    argv = ["inference", "--baseline", "--repeats", "2", "--frame-size", "24x32", "--loop", "--unprepared"]
    records = figures(capsys, *argv)
    assert variants(records, "chunk_s") == {"engine", "engine-unprepared", "baseline"}
    assert variants(records, "loop_total_s") == variants(records, "loop_critical_s") == {"engine", "engine-unprepared"}
    loop = next(r for r in records if r["figure"] == "loop_total_s" and r["variant"] == "engine")
    assert loop["extra"]["prefetch_s"] > 0 and loop["extra"]["cpu_s_per_chunk"] > 0
    engine = next(r for r in records if r.get("variant") == "engine")
    assert engine["ratio"]["speedup_vs_baseline"] > 0 and engine["extra"]["images_encoded_per_call"] == 4


def test_bench_train(capsys):
    argv = ["train", "--baseline", "--ema-compare", "--jitter-variants", "1", "--batch-size", "2", "--repeats", "1"]
    records = figures(capsys, *argv, "--image-size", "32", "--no-isolate")
    assert variants(records, "samples_per_s") == {"cache", "cache-ema-whole", "cache-jitter1", "baseline"}
    assert variants(records, "cache_build_images_per_s") == {"clean", "jitter1"}
    assert any(r["figure"] == "ema_fix_step_s" for r in records)
    whole, ours = (
        next(r for r in records if r["figure"] == "ema_update_s" and r["variant"] == v)
        for v in ("cache-ema-whole", "cache")
    )
    assert (
        ours["extra"]["elements_averaged"] < whole["extra"]["elements_averaged"]
    )  # the frozen encoder is not averaged


def test_bench_data(capsys):
    argv = ["data", "--baseline", "--repeats", "1", "--episodes", "2", "--steps", "20", "--image-size", "32"]
    records = figures(capsys, *argv, "--batch-size", "4", "--workers", "0", "--memory", "--no-isolate")
    assert variants(records, "samples_per_s") == {"raw", "reader", "loader-w0"}
    assert len([r for r in records if r["figure"] == "peak_memory_mb"]) == 2  # two dataset sizes


def test_bench_fk(capsys):
    records = figures(capsys, "fk", "--baseline", "--repeats", "2", "--configs", "50")
    assert variants(records, "seconds_per_config") == {"batched", "inference-call", "per-config"}


def test_bench_encoder(capsys):
    records = figures(capsys, "encoder", "--baseline", "--repeats", "2", "--batch", "4")
    assert variants(records, "images_per_s") == {"encoder", "eager"}
    (fig,) = [r for r in records if r["variant"] == "encoder"]
    assert fig["extra"]["relative_difference"] == 0.0  # tiny-cnn has no inference copy: the same network
    assert fig["config"]["inference_copy"] is False and "speedup_vs_eager" in fig["ratio"]


def test_bench_sim(capsys):
    pytest.importorskip("mujoco")
    argv = ["sim", "--baseline", "--repeats", "2", "--size", "16", "--episodes", "1", "--episode-seconds", "0.5"]
    records = figures(capsys, *argv)
    assert variants(records, "control_step_s") == {"step+render", "physics", "render", "render-per-camera"}
    assert variants(records, "control_loop_hz") == {"engine-async", "naive-sync"}
    assert variants(records, "collect_episodes_per_min") == {"expert"}


def test_bench_all_lists_the_standard_set():
    from panoptes.cli.bench import standard_set
    from panoptes.cli.main import build_parser

    names = [argv[0] for argv in standard_set()]
    assert set(names) == {"inference", "train", "data", "sim", "fk", "contention"}
    # contention's same-run baseline is the run without the busy processes
    assert all("--baseline" in argv for argv in standard_set() if argv[0] != "contention")
    parser = build_parser()
    for argv in standard_set():  # every line of `make bench` parses
        assert parser.parse_args(["bench", *argv]).bench_command == argv[0]


def test_bench_contend_starts_busy_processes_for_the_run(capsys):
    records = figures(capsys, "fk", "--repeats", "2", "--configs", "20", "--contend", "1")
    assert all(r["machine"]["contend"] == 1 for r in records)


@pytest.mark.slow  # two bench processes: about 25 s here
def test_bench_contention_compares_with_and_without_a_busy_core(capsys):
    argv = ["contention", "--workloads", "chunk", "--repeats", "1", "--busy", "1"]
    (record,) = figures(capsys, *argv)
    assert record["figure"] == "chunk_s" and record["variant"] == "busy1"
    assert record["ratio"]["vs_quiet"] > 0 and "met" in record["target"]
    assert record["extra"]["threads_quiet"] == [1] and record["extra"]["threads_contended"] == [1]


def test_bench_precision_reports_the_bf16_action_difference(capsys):
    records = figures(capsys, "precision", "--repeats", "2")
    assert variants(records, "action_diff_vs_fp32_rad") == {"auto", "bf16", "bf16-unprepared"}
    bf16 = next(r for r in records if r["variant"] == "bf16")
    assert 0 <= bf16["extra"]["max_rad"] < 1.0 and bf16["config"]["engine"]["encoder_precision"] == "bf16"


def test_bench_serve_compares_local_with_the_server_and_sizes_a_request(capsys):
    records = figures(capsys, "serve", "--repeats", "2", "--paper-experiment", EXPERIMENT, "--frames", "noise")
    assert variants(records, "chunk_s") == {"local", "server"}
    server = next(r for r in records if r.get("variant") == "server")
    assert server["extra"]["request_bytes"] > 0 and 0 < server["extra"]["server_inference_s"] <= server["median"]
    assert variants(records, "jpeg_encode_s") == {"request", "new-step", "frame"}
    size = next(r for r in records if r["figure"] == "request_bytes")
    assert size["config"]["cameras"] == 21 and size["config"]["T_o"] == 2 and size["config"]["frame_hw"] == [224, 224]
    assert 0 < size["ratio"]["vs_raw_pixels"] < 1
