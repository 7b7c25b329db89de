"""`panoptes teleop ...`, `panoptes rollout` and `panoptes hw ...`, added to the `panoptes` command
through the entry-point group ``panoptes.cli`` (``register_commands``). Keyboard and screen live
here; the drivers and sessions below only see event queues and status records."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import queue
import sys
import time
from contextlib import ExitStack
from typing import Any

from panoptes import threads
from panoptes.cli.serve_cmd import serve_arguments
from panoptes_hw.config import InterruptChoice, load_hardware_config


def _known_errors() -> tuple[type[BaseException], ...]:
    from panoptes_hw.cameras.rig import CameraDeviceMissing, CameraStartError
    from panoptes_hw.dynamixel.errors import DynamixelError

    return (DynamixelError, CameraDeviceMissing, CameraStartError, FileNotFoundError, ConnectionError, TimeoutError)


def _sigterm_as_interrupt() -> None:
    """`kill` (SIGTERM) unwinds like Ctrl-C, so the follower's torque goes off on the way out; both
    wait for the bus transaction in progress to end (``panoptes_hw.interrupts``)."""
    from panoptes_hw import interrupts

    interrupts.install()


def _print_error(error: BaseException) -> None:
    """A torque-off that could not be confirmed is printed in red: the arm may still be live."""
    from panoptes_hw.dynamixel.errors import TorqueOffError

    if isinstance(error, TorqueOffError):
        red, plain = ("", "") if os.environ.get("NO_COLOR") else ("\033[1;31m", "\033[0m")
        print(f"{red}DANGER: {error}{plain}", file=sys.stderr, flush=True)
    else:
        print(f"error: {error}", file=sys.stderr)


def _interrupt_code(error: BaseException | None) -> int:
    from panoptes_hw.interrupts import exit_code

    return exit_code(error) if error is not None else 130


def _ask_keep(prompt: str, choice: InterruptChoice) -> bool:
    if choice is InterruptChoice.SAVE:
        return True
    if choice is InterruptChoice.DISCARD or not sys.stdin.isatty():
        return False
    while True:
        answer = input(f"{prompt} [s]ave / [d]iscard: ").strip().lower()
        if answer in ("s", "save"):
            return True
        if answer in ("d", "discard"):
            return False


def _config(args) -> Any:
    return load_hardware_config(args.config, args.set or [])


def _robot(cfg) -> Any:
    from panoptes.robot.registry import get_robot

    robot = get_robot(cfg.robot)
    cfg.check(robot)
    return robot


def _warn_latency(*arms) -> None:
    for arm in arms:
        check = arm.latency_check
        if check is not None and not check.ok:
            print(f"WARNING: {check.message}", file=sys.stderr)


# ---- teleop record ------------------------------------------------------------------------------


def cmd_teleop_record(args) -> int:
    from panoptes.data.writer import ShardWriter
    from panoptes_hw.cameras.rig import CameraRig
    from panoptes_hw.clock import MonotonicClock
    from panoptes_hw.dynamixel.arm import DynamixelArm
    from panoptes_hw.teleop import TeleopSession
    from panoptes_hw.terminal import TELEOP_HELP, TELEOP_KEYS, KeyReader, StatusDisplay

    cfg = _config(args)
    robot = _robot(cfg)
    if cfg.leader is None:
        print(f"{args.config} has no leader arm; teleoperation needs one (a `leader:` section)", file=sys.stderr)
        return 2
    if args.on_interrupt:
        cfg.teleop.on_interrupt = InterruptChoice(args.on_interrupt)
    t = cfg.teleop
    writer = ShardWriter(
        args.output or t.output,
        robot=robot,
        cameras=cfg.cameras.camera_names,
        obs_hz=t.obs_hz,
        control_hz=t.control_hz,
        source="teleop",
        task=args.task or t.task,
        jpeg_quality=t.jpeg_quality,
    )
    _sigterm_as_interrupt()
    events: queue.Queue = queue.Queue()
    session = None
    interrupted, error = None, None
    print(f"recording into {writer.root} ({writer.n_episodes} episodes there). {TELEOP_HELP}", file=sys.stderr)
    try:
        with ExitStack() as stack:
            rig = stack.enter_context(CameraRig(cfg.cameras))
            leader = stack.enter_context(DynamixelArm(cfg.leader, robot))
            follower = stack.enter_context(DynamixelArm(cfg.follower, robot))
            _warn_latency(leader, follower)
            session = TeleopSession(
                leader=leader,
                follower=follower,
                cameras=rig,
                writer=writer,
                config=t,
                clock=MonotonicClock(),
                events=events,
                on_status=None if args.no_display else StatusDisplay(),
            )
            stack.enter_context(KeyReader(events, TELEOP_KEYS))
            print("moving the follower slowly to the leader's pose...", file=sys.stderr)
            session.prepare()
            session.run()
    except KeyboardInterrupt as e:
        interrupted = e
    except _known_errors() as e:
        error = e
    # The arms are closed here (follower torque off) and the cameras stopped, whatever happened.
    if session is not None:
        if session.pending:
            keep = _ask_keep(
                f"episode {session.episode_id} was interrupted ({session.episode_steps} steps).", t.on_interrupt
            )
            session.resolve_pending(keep)
        session.close()
        s = session.summary
        print(
            f"saved {len(s.saved)} episode(s) {s.saved}, discarded {len(s.discarded)}; {writer.n_episodes} in {writer.root}",
            file=sys.stderr,
        )
        for f in s.faults:
            print(f"fault during the session: {f}", file=sys.stderr)
    if error is not None:
        _print_error(error)
        return 1
    return _interrupt_code(interrupted) if interrupted is not None else 0


# ---- teleop calibrate ---------------------------------------------------------------------------


def cmd_teleop_calibrate(args) -> int:
    from panoptes_hw.dynamixel.arm import DynamixelArm
    from panoptes_hw.dynamixel.calibration import calibrate

    cfg = _config(args)
    robot = _robot(cfg)
    arm_cfg = cfg.leader if args.arm == "leader" else cfg.follower
    if arm_cfg is None:
        print(f"{args.config} has no {args.arm} arm", file=sys.stderr)
        return 2
    out = args.output or arm_cfg.calibration
    if not out:
        print(f"give --output, or set {args.arm}.calibration in {args.config}", file=sys.stderr)
        return 2
    _sigterm_as_interrupt()
    # Connect without the calibration file: it is what this command makes (a first run has none).
    connect_cfg = dataclasses.replace(arm_cfg, calibration=None)
    try:
        with DynamixelArm(connect_cfg, robot) as arm:  # torque stays off: move the arm by hand
            _warn_latency(arm)
            input(
                f"[1/2] Put the {args.arm} arm in its home pose: every joint straight, the snake pointing up. Enter: "
            )
            home = arm.read_state().ticks
            input(
                "[2/2] Bend every joint about 45 deg in its positive direction (right-handed about its axis: "
                "even joints about +x, odd joints about -y; see hardware_drivers/README.md). Enter: "
            )
            bent = arm.read_state().ticks
        cal = calibrate(
            arm=args.arm,
            model=arm_cfg.model,
            ticks_per_turn=arm.table.ticks_per_turn,
            servo_ids=arm_cfg.ids,
            joint_names=robot.joint_names,
            home_ticks=home,
            positive_ticks=bent,
        )
    except KeyboardInterrupt as e:
        return _interrupt_code(e)
    except _known_errors() as e:
        _print_error(e)
        return 1
    path = cal.save(out)
    for j in cal.joints:
        print(f"  {j.joint}: servo {j.servo_id}, offset {j.offset_ticks:+d} ticks, sign {j.sign:+d}")
    print(f"wrote {path}")
    return 0


# ---- teleop cameras status ----------------------------------------------------------------------


def cmd_cameras_status(args) -> int:
    from panoptes_hw.cameras.rig import CameraRig

    cfg = _config(args)
    _robot(cfg)
    try:
        with CameraRig(cfg.cameras) as rig:
            end = time.monotonic() + args.seconds
            while time.monotonic() < end:
                rig.latest_frames()
                time.sleep(1 / 30)
            stats = rig.stats()
    except _known_errors() as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    devices = {c.name: c.device or c.source.value for c in cfg.cameras.devices}
    print(f"{'camera':<14} {'fps':>5} {'frames':>7} {'fail':>5} {'black':>5} {'restart':>7} {'dropout':>8} "
          f"{'age p50':>8} {'age p99':>8}  device")  # fmt: skip
    for s in stats:
        age50 = "-" if math.isnan(s.age_p50_s) else f"{1e3 * s.age_p50_s:.0f} ms"
        age99 = "-" if math.isnan(s.age_p99_s) else f"{1e3 * s.age_p99_s:.0f} ms"
        print(
            f"{s.camera:<14} {s.capture_fps:5.1f} {s.frames:7d} {s.read_failures:5d} {s.black_frames:5d} "
            f"{s.restarts:7d} {100 * s.dropout_rate:7.1f}% {age50:>8} {age99:>8}  {devices[s.camera]}"
            + ("" if s.alive else "  (capture process down)")
        )
    return 0


# ---- rollout ------------------------------------------------------------------------------------


def cmd_rollout(args) -> int:
    import numpy as np

    from panoptes.data.writer import ShardWriter
    from panoptes.training.checkpoint import load_policy
    from panoptes_hw.clock import MonotonicClock
    from panoptes_hw.episodes import EpisodeStream
    from panoptes_hw.robot import PanoptesRobot
    from panoptes_hw.rollout import RolloutEvent, run_rollout
    from panoptes_hw.terminal import KeyReader

    cfg = _config(args)
    robot = _robot(cfg)
    if args.duration:
        cfg.rollout.max_duration_s = args.duration
    from panoptes.cli.serve_cmd import policy_choice

    checkpoint = policy_choice(args)
    # threads from the free cores (or --threads / OMP_NUM_THREADS), then the runner's ticks follow the
    # load (threads.govern); without a choice torch takes every core and spins on the ones another job holds
    threads.configure(args.threads, why="rollout")
    if checkpoint is None:  # the policy runs in `panoptes serve` elsewhere; every action is checked here
        from panoptes.serve.client import RemotePolicy

        policy = RemotePolicy.connect(
            args.policy_server, robot, token_file=args.token_file, timeout_s=args.policy_timeout
        )
        blink_mode, source = policy.blink_mode, f"policy server {args.policy_server}"
    else:
        from panoptes.policy.inference import InferenceEngine

        loaded = load_policy(checkpoint, robot=robot)
        policy = InferenceEngine(loaded.policy)  # the same fast path as `panoptes sim eval` and `bench inference`
        blink_mode, source = loaded.cfg.blink.mode.value, str(checkpoint)
    record = args.record or cfg.rollout.record
    stream = None
    if record:
        writer = ShardWriter(
            record, robot=robot, cameras=cfg.cameras.camera_names, obs_hz=cfg.rollout.obs_hz,
            control_hz=cfg.rollout.control_hz, source="rollout", task=args.task,
        )  # fmt: skip
        stream = EpisodeStream(writer)
    keys = {" ": RolloutEvent.ESTOP, "e": RolloutEvent.ESTOP, "q": RolloutEvent.STOP}
    events: queue.Queue = queue.Queue()
    _sigterm_as_interrupt()
    print("keys: space or e EMERGENCY STOP (torque off) | q end the rollout | Ctrl-C abort", file=sys.stderr)
    interrupted, error, result = None, None, None
    try:
        with PanoptesRobot(cfg, robot) as real, KeyReader(events, keys):
            _warn_latency(real.follower)
            result = run_rollout(
                policy=policy,
                robot=real,
                config=cfg.rollout,
                clock=MonotonicClock(),
                events=events,
                blink_mode=blink_mode,
                stream=stream,
            )
    except KeyboardInterrupt as e:
        interrupted = e
    except _known_errors() as e:
        error = e
    if stream is not None:
        if stream.open:
            clean = result is not None and not result.estopped
            keep = (
                True
                if clean
                else _ask_keep(f"rollout {stream.episode_id} did not end normally.", cfg.teleop.on_interrupt)
            )
            entry = stream.finish(keep, {"source": "rollout", "checkpoint": source})
            print(f"{'saved' if entry else 'discarded'} rollout {stream.episode_id} in {record}", file=sys.stderr)
        stream.close()
    if result is not None:
        print(
            f"rollout: {result.ticks} ticks, {result.chunks} chunks, {result.skipped_actions} actions skipped "
            f"(latency), velocity limit hit on {result.velocity_limited} ticks"
            + (
                f"; chunk latency p50 {np.percentile(result.inference_s, 50) * 1e3:.0f} ms, "
                f"p95 {np.percentile(result.inference_s, 95) * 1e3:.0f} ms"
                if result.inference_s
                else ""
            )
            + (", EMERGENCY STOP" if result.estopped else ""),
            file=sys.stderr,
        )
    if error is not None:
        _print_error(error)
        from panoptes.errors import PolicyUnavailable

        if isinstance(error, PolicyUnavailable):  # the runner held the measured pose; disconnect confirmed torque off
            print("the follower held where it was when the chunks stopped; its torque is off", file=sys.stderr)
        return 1
    return _interrupt_code(interrupted) if interrupted is not None else 0


# ---- hw bench / hw emulator ---------------------------------------------------------------------


def cmd_bench(args) -> int:
    from panoptes_hw.bench import bench_cameras, bench_loop, bench_sync_read, format_report

    ids = tuple(args.ids)
    chain = dict(port=args.port, baudrate=args.baud, ids=ids)
    target = f"{len(ids)} servos {list(ids)} on {args.port} at {args.baud} bit/s" if args.port else ""
    try:
        loop = None if "loop" in args.skip else bench_loop(args.seconds, **chain)
        rtt = None if "rtt" in args.skip else bench_sync_read(args.reads, **chain)
    except (*_known_errors(), ValueError) as e:
        _print_error(e)
        return 1
    cams = None
    if "cameras" not in args.skip:
        cams = bench_cameras(args.cameras, args.seconds, args.width, args.height)
    print(format_report(loop, rtt, cams, target=target))
    return 0


def cmd_emulator(args) -> int:
    from panoptes_hw.emulator import EmulatorConfig, ServoChain

    chain = ServoChain(EmulatorConfig(ids=tuple(range(args.servos))))
    if args.wave:
        chain.hand_motion = lambda t: [2048 + 300 * math.sin(0.6 * t + k) for k in range(args.servos)]
    _sigterm_as_interrupt()
    with chain:
        print(chain.port, flush=True)
        print(
            f"emulating {args.servos} XC330-M288-T servos (ids 0-{args.servos - 1}) on {chain.port}; "
            f"use it with e.g. --set follower.port={chain.port}. Ctrl-C ends.",
            file=sys.stderr,
        )
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            return 0


# ---- hw twin ------------------------------------------------------------------------------------


def _at(spec: str, what: str) -> tuple[str, float, float]:
    """'NAME@T:V' -> (NAME, T seconds after the start, V)."""
    try:
        name, rest = spec.split("@", 1)
        t, _, v = rest.partition(":")
        return name, float(t), float(v or 0.0)
    except ValueError:
        raise SystemExit(f"{what} wants NAME@SECONDS[:VALUE], e.g. 3@10:80, got {spec!r}") from None


def cmd_twin(args) -> int:
    import logging

    from panoptes_hw.twin import SimTwin, TwinConfig

    if args.figures:
        from panoptes_hw.twin.figures import expert_through_twin, policy_through_twin

        seeds = list(range(args.seed, args.seed + (args.episodes or 3)))
        if args.checkpoint:
            figures = policy_through_twin(args.checkpoint, args.task, seeds, size=args.size)
        else:
            figures = expert_through_twin(args.task, seeds, size=args.size, n_cameras=args.cameras)
        for line in figures.lines():
            print(line)
        return 0
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    overrides = {"episode_seconds": args.episode_seconds} if args.episode_seconds else {}
    cfg = TwinConfig(
        task=args.task, seed=args.seed, episodes=args.episodes, width=args.size, height=args.size,
        run_dir=args.run_dir, expert_leader=not args.no_expert, task_overrides=overrides,
    )  # fmt: skip
    if args.cameras:
        from panoptes.robot.registry import get_robot

        cfg.cameras = tuple(get_robot("robopanoptes").camera_names[: args.cameras])
    faults = [("overheat", *_at(f, "--overheat")) for f in args.overheat or []]
    faults += [("stall", *_at(f, "--stall-camera")) for f in args.stall_camera or []]
    faults += [("kill", *_at(f, "--kill-camera")) for f in args.kill_camera or []]
    _sigterm_as_interrupt()
    try:
        with SimTwin(cfg) as twin:
            print(
                f"twin of {args.task} (seed {args.seed}) running: follower {twin.run_dir / 'follower'} -> "
                f"{twin.follower.port}, leader {twin.run_dir / 'leader'} -> {twin.leader.port}, cameras "
                f"{twin.run_dir / 'cameras.json'}. Use hardware_drivers/configs/twin.yaml. Ctrl-C ends.",
                file=sys.stderr, flush=True,
            )  # fmt: skip
            t0, reported = time.monotonic(), 0
            # after the last episode, stay until the follower's torque is off: the rollout or session
            # driving it ends on its own and turns it off, instead of finding its port gone
            while twin.error is None and (args.linger or not twin.done.is_set() or twin.follower_holding()):
                time.sleep(0.1)
                for score in twin.stats.scores[reported:]:
                    print(json.dumps({"episode": reported, **score}), flush=True)
                    reported += 1
                now = time.monotonic() - t0
                for f in [f for f in faults if f[2] <= now]:
                    faults.remove(f)
                    kind, name, _, value = f
                    if kind == "overheat":
                        twin.overheat(int(name), value or 80.0)
                    elif kind == "stall":
                        twin.stall_camera(name, value or 3.0)
                    else:
                        twin.kill_camera(name)
                    print(f"twin fault at {now:.1f} s: {kind} {name} {value or ''}", file=sys.stderr, flush=True)
            error = twin.error
    except KeyboardInterrupt as e:
        error, code = None, _interrupt_code(e)
    else:
        code = 0
    s = twin.stats
    print(
        json.dumps({"scores": s.scores, "real_time_factor": round(s.real_time_factor, 3), "late_ticks": s.late_ticks,
                    "ticks": s.ticks, "frames": s.frames}),
    )  # fmt: skip
    if error is not None:
        print(f"error: the twin's simulation failed: {error}", file=sys.stderr)
        return 1
    return code


# ---- registration -------------------------------------------------------------------------------


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, help="hardware config YAML (examples in hardware_drivers/configs/)")
    p.add_argument(
        "--set", action="append", metavar="KEY=VALUE", help="override a config value, e.g. follower.port=/dev/pts/3"
    )


def register(subparsers) -> None:
    teleop = subparsers.add_parser("teleop", help="leader-follower teleoperation on the real robot")
    tsub = teleop.add_subparsers(dest="teleop_command", metavar="SUBCOMMAND")
    tsub.required = True

    rec = tsub.add_parser("record", help="record demonstrations: the follower tracks the leader at 30 Hz")
    _common(rec)
    rec.add_argument("--output", help="dataset folder (default: teleop.output in the config)")
    rec.add_argument("--task", help="task name stored in the manifest")
    rec.add_argument(
        "--on-interrupt", choices=[c.value for c in InterruptChoice], help="what to do with an interrupted episode"
    )
    rec.add_argument("--no-display", action="store_true", help="no live status display")
    rec.set_defaults(func=cmd_teleop_record)

    cal = tsub.add_parser("calibrate", help="make an arm's calibration file (joint offsets and signs)")
    _common(cal)
    cal.add_argument("--arm", choices=["leader", "follower"], required=True)
    cal.add_argument("--output", help="calibration file (default: the arm's calibration path in the config)")
    cal.set_defaults(func=cmd_teleop_calibrate)

    cams = tsub.add_parser("cameras", help="camera health")
    csub = cams.add_subparsers(dest="cameras_command", metavar="SUBCOMMAND")
    csub.required = True
    status = csub.add_parser("status", help="capture rate, failures, restarts, dropout rate and frame age per camera")
    _common(status)
    status.add_argument("--seconds", type=float, default=5.0)
    status.set_defaults(func=cmd_cameras_status)

    roll = subparsers.add_parser("rollout", help="run a trained policy on the real robot")
    _common(roll)
    roll.add_argument("--checkpoint", help="a panoptes checkpoint (.ckpt)")
    serve_arguments(roll)
    roll.add_argument("--record", help="record the rollout into this dataset folder (same shard format)")
    roll.add_argument("--task", help="task name stored with the recording")
    roll.add_argument("--duration", type=float, help="seconds (default: rollout.max_duration_s)")
    threads.add_argument(roll)
    roll.set_defaults(func=cmd_rollout)

    hw = subparsers.add_parser("hw", help="hardware tools: benchmarks and the servo emulator")
    hsub = hw.add_subparsers(dest="hw_command", metavar="SUBCOMMAND")
    hsub.required = True
    bench = hsub.add_parser("bench", help="loop jitter, sync-read round trip, camera pipeline throughput")
    bench.add_argument("--seconds", type=float, default=5.0)
    bench.add_argument("--reads", type=int, default=500, help="sync reads to time")
    bench.add_argument("--cameras", type=int, default=21)
    bench.add_argument("--width", type=int, default=640)
    bench.add_argument("--height", type=int, default=480)
    bench.add_argument("--skip", nargs="*", default=[], choices=["loop", "rtt", "cameras"])
    bench.add_argument(
        "--port", help="measure this chain (a real arm or any emulator) instead of the built-in emulator; "
        "nothing is moved: the torque is left as it is and goals equal present positions"
    )  # fmt: skip
    bench.add_argument("--baud", type=int, default=4_000_000, help="baud rate of --port (default 4000000)")
    bench.add_argument("--ids", type=int, nargs="+", default=list(range(9)), help="servo ids (default 0-8)")
    bench.set_defaults(func=cmd_bench)
    emu = hsub.add_parser("emulator", help="serve emulated XC330 servos on a pseudo-terminal (prints its path)")
    emu.add_argument("--servos", type=int, default=9)
    emu.add_argument("--wave", action="store_true", help="move the (torque-off) servos as if a hand moved a leader")
    emu.set_defaults(func=cmd_emulator)
    twin = hsub.add_parser("twin", help="the simulated twin: the MuJoCo task behind emulated chains and cameras")
    twin.add_argument("--task", default="sweep-easy", help="a registered sim task (panoptes sim tasks)")
    twin.add_argument("--seed", type=int, default=0, help="the first episode's seed; then seed+1, ...")
    twin.add_argument("--episodes", type=int, help="stop after this many episodes (default: until Ctrl-C)")
    twin.add_argument("--episode-seconds", type=float, help="override the task's episode length")
    twin.add_argument("--size", type=int, default=96, help="camera render size (square)")
    twin.add_argument("--run-dir", default="/tmp/panoptes-twin", help="where the port links and cameras.json go")
    twin.add_argument("--no-expert", action="store_true", help="the leader stays at home (for rollouts)")
    twin.add_argument("--overheat", action="append", metavar="JOINT@S[:C]", help="heat a joint at S s to C degC")
    twin.add_argument("--stall-camera", action="append", metavar="CAM@S[:D]", help="stall a camera for D s")
    twin.add_argument("--kill-camera", action="append", metavar="CAM@S", help="kill a camera at S s")
    twin.add_argument(
        "--linger", action="store_true",
        help="after --episodes keep the chains up until Ctrl-C (without it: until the follower's torque is off)",
    )  # fmt: skip
    twin.add_argument(
        "--checkpoint", help="with --figures: this checkpoint through `panoptes rollout` (configs/twin.yaml), "
        "one rollout per seed, against its `panoptes sim eval` on the same seeds",
    )  # fmt: skip
    twin.add_argument("--figures", action="store_true", help="print the expert-through-twin and real-time figures")
    twin.add_argument("--cameras", type=int, help="render only the first N cameras")
    twin.set_defaults(func=cmd_twin)


class _Commands:
    """The entry point's object: callable with the subparsers (what ``panoptes.cli.main`` does),
    and with ``register(subparsers)`` (docs/contracts.md, "CLI")."""

    def __call__(self, subparsers) -> None:
        register(subparsers)

    register = staticmethod(register)


register_commands = _Commands()
