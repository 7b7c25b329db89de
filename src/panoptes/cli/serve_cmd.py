"""``panoptes serve``: a policy server, so the policy runs on a GPU machine beside the robot.

It loads the checkpoint once, warms it up, prints one JSON line on stdout (the address it listens on,
the policy's cameras and device), then answers chunk requests until Ctrl-C or SIGTERM. The robot
side points ``panoptes rollout`` or ``panoptes sim eval`` at it with ``--policy-server HOST:PORT``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys

from panoptes import signals, threads
from panoptes.errors import ConfigError
from panoptes.serve.protocol import DEFAULT_PORT, TOKEN_ENV


def register(subparsers) -> None:
    p = subparsers.add_parser("serve", help="serve a checkpoint's action chunks over gRPC (docs/serve.md)")
    p.add_argument("--checkpoint", required=True, help="a panoptes checkpoint (.ckpt)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to listen on; another than the loopback lets other machines steer the robot")  # fmt: skip
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help="TCP port (0: any free one, printed)")
    p.add_argument("--token-file", help=f"the shared token every request must carry (default: ${TOKEN_ENV})")
    p.add_argument("--device", default="auto", help="auto (cuda when there is one), cpu, cuda, cuda:1, ...")
    p.add_argument("--precision", choices=("auto", "fp32", "bf16"), default="auto", help="the inference engine's")
    threads.add_argument(p)
    p.set_defaults(func=_serve)


def serve_arguments(p: argparse.ArgumentParser) -> None:
    """--policy-server and its options (`panoptes sim eval`, `panoptes rollout`): in place of --checkpoint."""
    p.add_argument(
        "--policy-server", metavar="HOST:PORT", help="a `panoptes serve` policy server, in place of --checkpoint"
    )
    p.add_argument("--token-file", help="the policy server's token (default: $PANOPTES_SERVE_TOKEN)")
    p.add_argument("--policy-timeout", type=float, default=3.0, metavar="S",
                   help="a chunk not answered within S seconds: hold the follower where it is and stop")  # fmt: skip


def policy_choice(args: argparse.Namespace) -> str | None:
    """The --checkpoint, or None for --policy-server; exactly one of them."""
    if bool(args.checkpoint) == bool(args.policy_server):
        raise ConfigError("give --checkpoint CKPT or --policy-server HOST:PORT (one of them)")
    if args.policy_timeout <= 0:
        raise ConfigError(f"--policy-timeout {args.policy_timeout}: give seconds > 0")
    return args.checkpoint or None


def _serve(args: argparse.Namespace) -> int:
    from panoptes.serve.server import PolicyServer, ServeConfig, is_loopback, load_served_policy, read_token

    config = ServeConfig(
        checkpoint=args.checkpoint, host=args.host, port=args.port, device=args.device, precision=args.precision
    )
    token = read_token(args.token_file, dict(os.environ))  # before the (slow) load: a missing token fails at once
    # the server's own lines (refused requests) with the time they happened: it runs for hours
    logging.basicConfig(format="%(asctime)s %(name)s: %(message)s", level=logging.WARNING)
    threads.from_args(args, "policy server")
    engine, spec = load_served_policy(config)
    server = PolicyServer(engine, spec, token, config)
    address = server.start()
    if not is_loopback(config.host):
        print(f"warning: listening on {address}: any machine that reaches it and holds the token can steer the "
              "robot, and the token travels unencrypted (use a private link or an SSH tunnel)", file=sys.stderr)  # fmt: skip
    print(json.dumps({"serving": args.checkpoint, "address": address, "cameras": spec["camera_names"],
                      "T_o": spec["T_o"], "T_p": spec["T_p"], "device": spec["device"]}), flush=True)  # fmt: skip
    try:
        server.wait()
    except signals.Interrupted as e:
        server.stop()
        print(f"stopped by {signals.signal_name(e.signum)}: served {server.served} chunks, "
              f"refused {server.refused} requests", file=sys.stderr)  # fmt: skip
        return e.exit_code
    return 0
