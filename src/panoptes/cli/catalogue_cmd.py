"""``panoptes list``: every registry and its names."""

from __future__ import annotations

import argparse
import json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("list", help="list every registry and its registered names")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from panoptes import catalogue
    from panoptes.sim.scenarios import scenarios

    table = {name: reg.names() for name, reg in catalogue.registries().items()}
    table[scenarios.name] = scenarios.names()  # evaluation scenarios (sim eval --scenario)
    if args.json:
        print(json.dumps(table, indent=1))
    else:
        for name, names in table.items():
            print(f"{name}: {', '.join(names)}")
    return 0
