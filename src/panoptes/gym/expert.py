"""The task's scripted expert driving an environment, the way ``sim eval``'s ``expert`` row runs it.

The expert reads the simulator's privileged state and commands every control tick (30 Hz), not once
per observation, so it does not go through ``step(action)``: ``ExpertAgent.step`` runs one
observation period of ``panoptes.sim.collect.ExpertEpisode`` (the loop ``sim eval`` and ``sim
collect`` run) inside the environment, which observes, scores and ends the episode as usual. It is the
upper bound a policy's score is read against, measured through the same environment.
"""

from __future__ import annotations

from typing import Any

from panoptes.errors import ConfigError


class ExpertAgent:
    """The scripted expert of the environment's task, as an agent: ``reset(seed)``, then ``step()`` until the
    episode ends. Wrappers around ``env`` are passed by: the expert reads and commands the simulator."""

    def __init__(self, env) -> None:
        from panoptes.gym.env import PanoptesEnv

        self.env = getattr(env, "unwrapped", env)
        if not isinstance(self.env, PanoptesEnv):
            raise ConfigError(f"ExpertAgent drives a panoptes environment, got {type(self.env).__name__}")
        self._episode = None

    def reset(self, seed: int | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
        """Reset the environment (``seed`` as ``env.reset``) and start the expert's script."""
        from panoptes.sim.collect import ExpertEpisode

        obs, info = self.env.reset(seed=seed)
        self._episode = ExpertEpisode(self.env.sim, self.env.eval_seed)
        return obs, info

    def step(self):
        """One observation period with the expert in control: (obs, reward, terminated, truncated, info)."""
        if self._episode is None:
            raise ConfigError("call ExpertAgent.reset() before step()")
        return self.env.expert_step(self._episode)
