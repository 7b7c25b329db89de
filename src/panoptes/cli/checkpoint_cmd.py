"""``panoptes checkpoint``: bring outside checkpoints in (placeholder until the importer lands)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    return None
