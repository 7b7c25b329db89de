"""Policy architectures by name (``policy.arch``): ``build_policy(cfg, robot, stats)``.

``whole-body`` is panoptes' own policy (the default). ``robopanoptes-release`` reproduces the authors'
released network, token layout and pairing included, so their imported weights mean what they meant
(``panoptes.policy.release``). Every entry is a factory ``(cfg, robot, stats) -> nn.Module`` with the
interface ``InferenceEngine`` and ``load_policy`` use (docs/contracts.md, Policy).
"""

from __future__ import annotations

from torch import nn

from panoptes.catalogue import policies
from panoptes.config import ExperimentConfig
from panoptes.robot.description import RobotDescription


@policies.register("whole-body")
def whole_body(cfg: ExperimentConfig, robot: RobotDescription, stats: dict | None = None) -> nn.Module:
    from panoptes.policy.model import WholeBodyPolicy

    return WholeBodyPolicy(cfg, robot, stats)


@policies.register("robopanoptes-release")
def robopanoptes_release(cfg: ExperimentConfig, robot: RobotDescription, stats: dict | None = None) -> nn.Module:
    from panoptes.policy.release import ReleasePolicy

    return ReleasePolicy(cfg, robot)


def build_policy(cfg: ExperimentConfig, robot: RobotDescription, stats: dict | None = None) -> nn.Module:
    return policies.get(cfg.policy.arch)(cfg, robot, stats)
