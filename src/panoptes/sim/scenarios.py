"""Evaluation scenarios (the paper's test perturbations), by name.

A scenario is camera faults (runtime/faults.py, the same injector hardware rollouts use), task
changes (unseen colours or shapes) and a robot appearance. ``scenarios`` is a ``Registry``, so
plugins can add their own through the entry-point group ``panoptes.scenarios``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from panoptes.registry import Registry
from panoptes.runtime.faults import FaultConfig
from panoptes.sim.mjcf import AppearanceKind, RobotAppearance

scenarios: Registry[Scenario] = Registry("scenarios", "evaluation scenario")


@dataclass(frozen=True, kw_only=True)
class Scenario:
    name: str
    paper: str
    faults: FaultConfig = field(default_factory=FaultConfig)
    task_overrides: dict[str, Any] = field(default_factory=dict)
    appearance: RobotAppearance = field(default_factory=RobotAppearance)

    def faults_for(self, seed: int) -> FaultConfig:
        f = self.faults
        return FaultConfig(
            dropout_p=f.dropout_p, latency_p=f.latency_p, latency_min_s=f.latency_min_s,
            latency_max_s=f.latency_max_s, seed=seed,
        )  # fmt: skip


def _add(s: Scenario) -> None:
    scenarios.add(s.name, s)


_add(Scenario(name="nominal", paper="no perturbation"))
_add(Scenario(name="camera-dropout", paper="random camera dropout, 5 % per camera per step",
              faults=FaultConfig(dropout_p=0.05)))  # fmt: skip
_add(Scenario(name="camera-latency", paper="random latency: 10 % chance per step, delay uniform in 0-0.5 s",
              faults=FaultConfig(latency_p=0.10, latency_min_s=0.0, latency_max_s=0.5)))  # fmt: skip
_add(Scenario(name="unseen-colours", paper="T2: unseen object appearance", task_overrides={"palette": "unseen"}))
_add(Scenario(name="unseen-objects", paper="T3: unseen objects", task_overrides={"shapes": "unseen"}))
_add(Scenario(name="robot-appearance", paper="T5: robot appearance changed (stickers)",
              appearance=RobotAppearance(kind=AppearanceKind.STICKERS, seed=7)))  # fmt: skip


def get_scenario(name: str) -> Scenario:
    return scenarios.get(name)
