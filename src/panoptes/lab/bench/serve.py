"""``panoptes bench serve``: what the policy server costs over the loopback, and what a request weighs.

- ``chunk_s``, variants ``local`` and ``server``: one action chunk of the experiment (the cpu one by
  default, random weights) from the same stream of observations (one new step per call, as a runner
  delivers them), by the inference engine in this process and through ``panoptes serve`` in a child
  process on 127.0.0.1, interleaved. The server's figure is the client's round trip: JPEG encoding of
  the new step, the gRPC call, decoding and checks on the server, the policy. ``overhead_s`` is the
  difference of the medians.
- ``jpeg_encode_s`` and ``request_bytes`` for a configuration's cameras, T_o and frame size (the
  paper's by default: 21 cameras, T_o = 2, 224 x 224) on simulated frames of the task (``--frames
  sim``) or noise (``noise``, the worst case for JPEG): the encoding of one request from scratch, of
  the one new step of a steady-state request, and the serialised request's size against raw pixels.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from statistics import median
from typing import Any

import numpy as np

from panoptes.lab.bench.common import Figure, emit, interleaved, log
from panoptes.lab.bench.workloads import ObservationStream, bench_config, build_policy, config_summary, stand_in_stats

PAPER = "experiments/sweep/whole_body.yaml"
TOKEN = "bench-serve-token"  # not a secret: the server listens on the loopback for this run only


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--paper-experiment", default=PAPER, help="the configuration whose request size is measured")
    p.add_argument("--frames", choices=("sim", "noise"), default="sim", help="frames for the request-size figures")
    p.add_argument("--jpeg-quality", type=int, default=90, help="the client's JPEG quality")
    p.add_argument("--skip", nargs="*", default=[], choices=["chunk", "request"], help="figures to leave out")


def run(args: argparse.Namespace) -> list[dict[str, Any]]:
    records = []
    if "chunk" not in args.skip:
        records += chunk_figures(args)
    if "request" not in args.skip:
        records += request_figures(args)
    return records


def chunk_figures(args: argparse.Namespace) -> list[dict[str, Any]]:
    from panoptes.lab.bench.common import threads
    from panoptes.policy.inference import InferenceConfig, InferenceEngine
    from panoptes.serve.client import ClientConfig, RemotePolicy
    from panoptes.serve.server import server_process
    from panoptes.training.checkpoint import save_checkpoint

    cfg = bench_config(args.experiment, args.overrides, args.weights)
    policy, robot = build_policy(cfg)
    S = policy.encoder.spec.input_size
    stream = ObservationStream(robot, policy.n_cameras, policy.T_o, (S, S), 2 * args.repeats + 4)
    engine = InferenceEngine(policy, InferenceConfig())
    with tempfile.TemporaryDirectory(prefix="panoptes-bench-serve-") as tmp:
        ckpt = save_checkpoint(Path(tmp) / "bench.ckpt", cfg=cfg, robot=robot, policy=policy,
                               stats=stand_in_stats(robot))  # fmt: skip
        token = Path(tmp) / "token"
        token.write_text(TOKEN)
        log(f"serve: {cfg.name} local vs through `panoptes serve` on the loopback, {args.repeats} repeats")
        with server_process(ckpt, token, "--threads", str(threads())) as (_, address, _):
            remote = RemotePolicy(ClientConfig(address=address, token=TOKEN, jpeg_quality=args.jpeg_quality), robot)
            # each variant sees its own copy of the stream, one new step per call (its cache as a runner's)
            variants = {
                "local": lambda i: engine.predict_action(stream.obs(i + 2)),
                "server": lambda i: remote.predict_action(stream.obs(i + 2)),
            }
            times = interleaved(variants, args.repeats, warmup=1)
            remote.close()
    config = config_summary(cfg, frame_hw=[S, S], jpeg_quality=args.jpeg_quality, transport="gRPC over 127.0.0.1")
    s = remote.stats
    overhead = median(times["server"]) - median(times["local"])
    records = [emit(Figure(bench="serve", figure="chunk_s", variant="local", unit="s", samples=times["local"],
                           config={**config, "engine": engine.describe()}))]  # fmt: skip
    extra = {
        "overhead_s": overhead,
        "server_inference_s": median(list(s.inference_s)[-args.repeats :]),
        "server_s": median(list(s.server_s)[-args.repeats :]),
        "client_encode_s": median(list(remote.encode_stats.encode_s)[-args.repeats :]),
        "request_bytes": median(list(s.request_bytes)[-args.repeats :]),
    }
    records.append(emit(Figure(bench="serve", figure="chunk_s", variant="server", unit="s", samples=times["server"],
                               config=config, ratio={"vs_local": median(times["server"]) / median(times["local"])},
                               extra=extra)))  # fmt: skip
    log(f"serve: local {median(times['local']) * 1e3:.1f} ms, server {median(times['server']) * 1e3:.1f} ms "
        f"(overhead {overhead * 1e3:.1f} ms)")  # fmt: skip
    return records


def request_figures(args: argparse.Namespace) -> list[dict[str, Any]]:
    from panoptes.keys import CAMERA_VALID, IMAGES, JOINTS
    from panoptes.observations import get_variant
    from panoptes.robot.registry import get_robot
    from panoptes.serve import protocol
    from panoptes.serve.codec import FrameEncoder, encode_jpeg, fill_observation

    cfg = bench_config(args.paper_experiment, [], "random")
    robot = get_robot(cfg.robot)
    cameras = list(get_variant(cfg.observation.variant).cameras_for(robot))
    side = cfg.encoder.input_size or 224
    T_o = cfg.policy.T_o
    steps = _frames(args.frames, robot, cameras, side, T_o + args.repeats)  # (steps, N, H, W, 3)
    J = robot.n_joints

    def obs(k: int) -> dict[str, np.ndarray]:
        window = steps[k : k + T_o][None]
        return {IMAGES: window, CAMERA_VALID: np.ones((1, T_o, len(cameras)), bool), JOINTS: np.zeros((1, T_o, J), np.float32)}  # fmt: skip

    M = protocol.messages()
    fresh, steady, sizes, per_frame = [], [], [], []
    encoder = FrameEncoder(len(cameras), quality=args.jpeg_quality, keep=T_o + 1)
    for k in range(args.repeats):
        request = M["ChunkRequest"]()
        start = time.perf_counter()
        fill_observation(request.observation, obs(k), cameras, FrameEncoder(len(cameras), args.jpeg_quality))
        fresh.append(time.perf_counter() - start)
        sizes.append(request.ByteSize())
        if k == 0:
            fill_observation(M["ChunkRequest"]().observation, obs(0), cameras, encoder)  # the window before
        start = time.perf_counter()
        fill_observation(M["ChunkRequest"]().observation, obs(k + 1), cameras, encoder)  # one new step
        steady.append(time.perf_counter() - start)
        start = time.perf_counter()
        for image in steps[k]:  # every camera's frame of one step, alone (no protobuf, no reuse check)
            encode_jpeg(image, args.jpeg_quality)
        per_frame.append((time.perf_counter() - start) / len(cameras))
    raw = T_o * len(cameras) * side * side * 3
    config = {"experiment": cfg.name, "cameras": len(cameras), "T_o": T_o, "frame_hw": [side, side],
              "frames": args.frames, "jpeg_quality": args.jpeg_quality}  # fmt: skip
    return [
        emit(Figure(bench="serve", figure="jpeg_encode_s", variant="request", unit="s", samples=fresh, config=config,
                    extra={"frames": T_o * len(cameras)})),
        emit(Figure(bench="serve", figure="jpeg_encode_s", variant="new-step", unit="s", samples=steady,
                    config=config, extra={"frames": len(cameras)})),
        emit(Figure(bench="serve", figure="jpeg_encode_s", variant="frame", unit="s", samples=per_frame,
                    config=config)),
        emit(Figure(bench="serve", figure="request_bytes", unit="bytes", samples=sizes, config=config,
                    ratio={"vs_raw_pixels": median(sizes) / raw}, extra={"raw_pixel_bytes": raw})),
    ]  # fmt: skip


def _frames(kind: str, robot, cameras: list[str], side: int, n: int) -> np.ndarray:
    """(n, N, side, side, 3) uint8: n observation steps of the simulated task, or noise."""
    if kind == "noise":
        return np.random.default_rng(0).integers(0, 256, (n, len(cameras), side, side, 3), dtype=np.uint8)
    from panoptes.sim.backend import default_gl

    default_gl()
    from panoptes.sim.env import SimConfig, SimRobot
    from panoptes.sim.tasks import get_task

    out = []
    with SimRobot(get_task("sweep"), SimConfig(width=side, height=side, cameras=tuple(cameras)), robot) as env:
        env.reset(0)
        t = float(env.data.time)
        lo, hi = robot.joint_limits[:, 0], robot.joint_limits[:, 1]
        phase = np.linspace(0.0, np.pi, robot.n_joints)
        for k in range(n):  # the arm sways, so every step's frames are new (as they are in a rollout)
            env.command_joints(np.clip(0.4 * np.sin(0.5 * k + phase), lo, hi))
            env.clock.sleep_until(t + k / env.config.obs_hz)
            out.append(np.stack([f.image for f in env.latest_frames()]))
    return np.stack(out)
