"""``panoptes checkpoint import robopanoptes PATH.ckpt --out CKPT``: the authors' released checkpoint
as a panoptes checkpoint (``policy.arch: robopanoptes-release``), read without running its code."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    ckpt = sub.add_parser("checkpoint", help="bring outside checkpoints in")
    csub = ckpt.add_subparsers(dest="checkpoint_command", metavar="SUBCOMMAND")
    csub.required = True
    imp = csub.add_parser("import", help="convert an outside checkpoint to a panoptes checkpoint")
    isub = imp.add_subparsers(dest="format", metavar="FORMAT")
    isub.required = True
    p = isub.add_parser(
        "robopanoptes",
        help="the RoboPanoptes release's workspace checkpoint (sweep.ckpt); no pickled code is run",
    )
    p.add_argument("path", type=Path, help="the release's .ckpt (torch.save with dill)")
    p.add_argument("--out", type=Path, required=True, help="the panoptes checkpoint to write")
    p.add_argument("--robot", default="robopanoptes", help="robot description the imported policy drives")
    p.add_argument(
        "--weights",
        choices=["ema_model", "model"],
        default="ema_model",
        help="which state dict (the release deploys EMA)",
    )
    p.set_defaults(func=run_import)


def run_import(args: argparse.Namespace) -> int:
    from panoptes.interop.release_checkpoint import import_release_checkpoint
    from panoptes.robot import get_robot

    result = import_release_checkpoint(args.path, args.out, get_robot(args.robot), which=args.weights)
    print(f"{args.path} ({result.which}, global step {result.global_step}, epoch {result.epoch}) -> {result.out}")
    print(result.accounting.summary())
    for note in result.notes:
        print(f"note: {note}")
    print(f"run it: panoptes sim eval --checkpoint {result.out}  (or panoptes rollout --checkpoint {result.out})")
    return 0
