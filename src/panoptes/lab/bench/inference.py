"""``panoptes bench inference``: raw frames to an action chunk.

The engine (``panoptes.policy.inference``: rolling feature cache, one encoder batch of the newest
step's cameras, bf16 autocast where it pays, optional torch.compile) against the naive path measured
in the same run (``--baseline``): ``WholeBodyPolicy.predict_action`` on the raw frames, which
re-encodes all T_o x N_cam images in fp32 at every call, with no cache (and, like all our inference,
no colour jitter). Both see the same stream of observations (one new step per call, as a runner
delivers them) and the same generator seed per call, so the action difference bf16 costs is
reported too.
"""

from __future__ import annotations

import argparse
import time
from statistics import median
from typing import Any

from panoptes.lab.bench.common import Figure, emit, interleaved, log, measured, target
from panoptes.lab.bench.workloads import (
    REFERENCE,
    ObservationStream,
    as_tensors,
    bench_config,
    build_policy,
    config_summary,
    is_cpu_profile,
    is_paper_config,
)

PAPER_TARGET_S = 2.3  # paper configuration on a 2-core CPU, >= 4x faster than the 9.2 s reference
LOOP_TARGET_S = 0.5  # paper configuration, prefetch plus chunk call, on a 2-core CPU
CPU_TARGET_S = 0.1  # the cpu experiment, so a 10 Hz loop is possible on 2 cores


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--precision", default="auto", choices=["auto", "fp32", "bf16"], help="engine precision")
    p.add_argument("--ddim-steps", type=int, default=None, help="denoising steps (default: the experiment's)")
    p.add_argument(
        "--compile",
        default=None,
        metavar="PARTS",
        help="add a variant with these parts torch.compiled: encoder, denoiser or encoder,denoiser",
    )
    p.add_argument("--frame-size", default=None, help="raw frame HxW (default: the encoder's input, e.g. 224x224)")
    p.add_argument("--batch", type=int, default=1, help="observations per inference call")
    p.add_argument("--memory", action="store_true", help="also peak RSS of each path, each in its own process")
    p.add_argument(
        "--unprepared",
        action="store_true",
        help="also the engine without its prepared bf16 encoder (autocast over the fp32 encoder, as it was first built)",
    )
    p.add_argument(
        "--loop",
        action="store_true",
        help="also the runner's schedule per chunk: prefetch the older step, then the chunk (both steps new)",
    )
    p.add_argument("--no-isolate", dest="isolate", action="store_false", help="memory probes in this process (tests)")


def run(args: argparse.Namespace) -> list[dict[str, Any]]:
    import torch

    from panoptes.policy.inference import InferenceConfig, InferenceEngine

    cfg = bench_config(args.experiment, args.overrides, args.weights)
    policy, robot = build_policy(cfg)
    S = policy.encoder.spec.input_size
    frame_hw = _parse_hw(args.frame_size) if args.frame_size else (S, S)
    engines = {
        "engine": InferenceEngine(
            policy, InferenceConfig(precision=args.precision, num_inference_steps=args.ddim_steps)
        )
    }
    if args.unprepared:
        engines["engine-unprepared"] = InferenceEngine(
            policy,
            InferenceConfig(precision=args.precision, num_inference_steps=args.ddim_steps, prepare_encoder=False),
        )
    if args.compile:
        engines[f"engine-compiled-{args.compile.replace(',', '+')}"] = InferenceEngine(
            policy, InferenceConfig(precision=args.precision, num_inference_steps=args.ddim_steps, compile=args.compile)
        )
    n_steps = engines["engine"].num_inference_steps
    stream = ObservationStream(robot, policy.n_cameras, policy.T_o, frame_hw, args.repeats + 2, B=args.batch)
    config = config_summary(
        cfg, frame_hw=list(frame_hw), batch=args.batch, ddim_steps=n_steps, jitter_at_inference=False
    )
    outputs: dict[str, dict[int, torch.Tensor]] = {}

    def engine_call(name: str, engine: InferenceEngine):
        def call(i: int) -> None:  # call i sees the window ending at step i + 1: one new step per call
            out = engine.predict_action(stream.obs(i + 1), generator=torch.Generator().manual_seed(i))
            outputs.setdefault(name, {})[i] = out

        return call

    def baseline_call(i: int) -> None:
        obs = as_tensors(stream.obs(i + 1))
        out = policy.predict_action(obs, num_inference_steps=n_steps, generator=torch.Generator().manual_seed(i))
        outputs.setdefault("baseline", {})[i] = out

    variants = {name: engine_call(name, e) for name, e in engines.items()}
    if args.baseline:
        variants["baseline"] = baseline_call
    log(
        f"inference: {cfg.name}, {policy.n_cameras} cameras at {frame_hw}, {args.repeats} repeats, variants {list(variants)}"
    )
    first: dict[str, float] = {}
    for name, fn in variants.items():  # the first call: lazy initialisation, compilation, the padded first step
        start = time.perf_counter()
        fn(-1)
        first[name] = time.perf_counter() - start
        log(f"  first call of {name}: {first[name]:.2f} s")
    encoded_before = {}
    for name, e in engines.items():
        e.stats.encode_s.clear()
        e.stats.denoise_s.clear()
        encoded_before[name] = e.stats.images_encoded
    times = interleaved(variants, args.repeats, warmup=0)

    records = []
    for name, engine in engines.items():
        med = median(times[name])
        ratio: dict[str, float] = {}
        extra: dict[str, Any] = {
            "first_call_s": first[name],
            "rate_hz": 1.0 / med,
            "images_encoded_per_call": (engine.stats.images_encoded - encoded_before[name]) / args.repeats,
            "encode_s": median(engine.stats.encode_s),
            "denoise_s": median(engine.stats.denoise_s),
            "denoise_per_step_s": median(engine.stats.denoise_s) / n_steps,
        }
        if args.baseline:
            ratio["speedup_vs_baseline"] = median(times["baseline"]) / med  # the headline: the same run
            diffs = [(outputs[name][i] - outputs["baseline"][i]).abs().max().item() for i in range(args.repeats)]
            extra["max_action_diff_rad"] = max(diffs)
        tgt = None
        if is_paper_config(cfg) and args.batch == 1:
            extra["stored_reference"] = stored_reference(REFERENCE.chunk_s, REFERENCE.chunk_s / med)
            tgt = target(
                PAPER_TARGET_S,
                med,
                what="paper configuration, one chunk on this CPU (>= 4x the stored 9.2 s reference, another day)",
            )
        elif is_cpu_profile(cfg) and args.batch == 1:
            tgt = target(CPU_TARGET_S, med, what="cpu experiment, one chunk on 2 cores (a 10 Hz loop)")
        fig = Figure(
            bench="inference",
            figure="chunk_s",
            variant=name,
            unit="s",
            samples=times[name],
            config={**config, "engine": engine.describe()},
            ratio=ratio,
            target=tgt,
            extra=extra,
        )
        records.append(emit(fig))
    if args.baseline:
        base_extra = {
            "first_call_s": first["baseline"],
            "images_encoded_per_call": policy.T_o * policy.n_cameras * args.batch,
        }
        if is_paper_config(cfg) and args.batch == 1:
            base_extra["stored_reference"] = stored_reference(
                REFERENCE.chunk_s, REFERENCE.chunk_s / median(times["baseline"])
            )
        naive = "naive: WholeBodyPolicy.predict_action on raw frames; re-encodes every frame, fp32, no cache, no jitter"
        fig = Figure(
            bench="inference",
            figure="chunk_s",
            variant="baseline",
            unit="s",
            samples=times["baseline"],
            config={**config, "engine": naive},
            extra=base_extra,
        )
        records.append(emit(fig))
    _headline(records)
    if args.loop:
        records += loop_figures(args, cfg, policy, robot, engines, frame_hw, config)
    if args.memory:
        records += memory_figures(args, config)
    return records


def stored_reference(value: float, ratio: float) -> dict[str, Any]:
    """A published figure stored in the code (``workloads.REFERENCE``, measured on another
    day): context, never the headline; the same-run baseline (``--baseline``) is."""
    return {"value": value, "ratio": round(ratio, 3), "note": "stored reference, not measured in this run"}


def _headline(records: list[dict[str, Any]]) -> None:
    base = next((r for r in records if r.get("variant") == "baseline"), None)
    for r in records:
        line = f"inference: {r['variant']} {r['median']:.4g} s"
        if base is not None and r is not base:
            line += f"; same-run baseline {base['median']:.4g} s ({base['median'] / r['median']:.2f}x)"
        ref = (r.get("extra") or {}).get("stored_reference")
        if ref:
            line += f"; stored reference {ref['value']} s from another day: {ref['ratio']:.2f}x"
        log(line)


def loop_figures(args, cfg, policy, robot, engines, frame_hw, config) -> list[dict[str, Any]]:
    """The wall-clock runner's work per chunk when the policy is asked for a chunk every T_a ticks:
    both of the chunk's T_o = 2 steps are new; the older one is prefetched at its own tick (its 21
    encodings off the critical path), then the chunk call encodes the newest step and denoises.
    ``loop_critical_s`` is the chunk call, ``loop_total_s`` prefetch plus chunk: the compute one
    chunk costs the machine."""
    import torch

    if policy.T_o != 2:
        log(f"inference --loop: T_o = {policy.T_o}; the schedule measured here is for T_o = 2, skipped")
        return []
    n = args.repeats + 1
    stream = ObservationStream(robot, policy.n_cameras, policy.T_o, frame_hw, 2 * n + 2, B=args.batch, seed=1)
    variants = {}
    parts: dict[str, dict[str, list[float]]] = {}
    for name, engine in engines.items():

        def call(i: int, engine=engine, name=name) -> None:
            k = 2 * (i + 1) + 1  # chunk i: steps k - 1 and k, neither seen before
            obs = stream.obs(k)
            c0, t0 = time.process_time(), time.perf_counter()
            engine.prefetch({key: v[:, :1] for key, v in obs.items()})
            t1 = time.perf_counter()
            engine.predict_action(obs, generator=torch.Generator().manual_seed(i))
            c2, t2 = time.process_time(), time.perf_counter()
            if i >= 0:
                p = parts.setdefault(name, {"prefetch": [], "critical": [], "cpu": []})
                p["prefetch"].append(t1 - t0)
                p["critical"].append(t2 - t1)
                p["cpu"].append(c2 - c0)

        variants[f"loop-{name}"] = call
    log(f"inference --loop: prefetch + chunk per chunk, variants {list(variants)}")
    times = interleaved(variants, args.repeats, warmup=1)
    records = []
    for name in engines:
        p = parts[name]
        crit = p["critical"]
        total = times[f"loop-{name}"]
        for figure, samples in (("loop_critical_s", crit), ("loop_total_s", total)):
            tgt = None
            if is_paper_config(cfg) and args.batch == 1:
                tgt = target(LOOP_TARGET_S, median(samples), what="one paper-config chunk <= 0.5 s, prefetch counted")
            records.append(
                emit(
                    Figure(
                        bench="inference",
                        figure=figure,
                        variant=name,
                        unit="s",
                        samples=samples,
                        config={
                            **config,
                            "engine": engines[name].describe(),
                            "schedule": "prefetch older step, then chunk",
                        },
                        target=tgt if figure == "loop_total_s" else None,
                        extra={
                            "prefetch_s": median(p["prefetch"]),
                            "critical_s": median(crit),
                            # CPU seconds of this process per chunk (all threads): the compute, whatever
                            # else shares the machine
                            "cpu_s_per_chunk": median(p["cpu"]),
                        },
                    )
                )
            )
        log(
            f"inference --loop: {name} critical {median(crit):.3f} s, prefetch {median(p['prefetch']):.3f} s, "
            f"total {median(total):.3f} s, {median(p['cpu']):.3f} CPU s per chunk"
        )
    return records


def memory_figures(args: argparse.Namespace, config: dict[str, Any]) -> list[dict[str, Any]]:
    """Peak RSS of each path in its own process (model build plus a few calls)."""
    records = []
    paths = ["engine", "baseline"] if args.baseline else ["engine"]
    for path in paths:
        log(f"inference memory: {path} in its own process")
        out = measured(
            _memory_probe,
            isolate=args.isolate,
            experiment=args.experiment,
            overrides=list(args.overrides),
            weights=args.weights,
            path=path,
            precision=args.precision,
            frame_size=args.frame_size,
        )
        cfg = bench_config(args.experiment, args.overrides, args.weights)
        extra = {"reference_peak_mb": REFERENCE.inference_peak_gb * 1024} if is_paper_config(cfg) else None
        records.append(
            emit(
                Figure(
                    bench="inference",
                    figure="peak_rss_mb",
                    variant=path,
                    unit="MB",
                    samples=[out["peak_rss_mb"]],
                    config=config,
                    extra=extra,
                )
            )
        )
    return records


def _memory_probe(
    experiment: str, overrides: list[str], weights: str, path: str, precision: str, frame_size: str | None
) -> dict[str, Any]:
    import torch

    from panoptes.policy.inference import InferenceConfig, InferenceEngine

    cfg = bench_config(experiment, overrides, weights)
    policy, robot = build_policy(cfg)
    S = policy.encoder.spec.input_size
    hw = _parse_hw(frame_size) if frame_size else (S, S)
    stream = ObservationStream(robot, policy.n_cameras, policy.T_o, hw, 4)
    engine = InferenceEngine(policy, InferenceConfig(precision=precision))
    for k in range(1, 3):  # the first call (padded step) and one steady-state call
        if path == "engine":
            engine.predict_action(stream.obs(k))
        else:
            with torch.no_grad():
                policy.predict_action(as_tensors(stream.obs(k)))
    return {}


def _parse_hw(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"--frame-size must look like 480x640 (HxW), got {text!r}") from None
    return h, w
