"""The simulated RoboPanoptes benchmark as Gymnasium environments (``pip install 'panoptes[gym,sim]'``).

``import panoptes.gym`` registers them; making one builds its scene::

    import gymnasium as gym
    import panoptes.gym

    env = gym.make("panoptes/Sweep-v0", scenario="camera-dropout", width=64, height=64)

Registration imports only Gymnasium: the simulator, torch and the kinematics load when an environment
is made. See docs/gym.md.
"""

from __future__ import annotations

from panoptes.gym.expert import ExpertAgent

# environment id -> the task it runs (panoptes.sim.tasks)
ENVIRONMENTS = {
    "panoptes/Sweep-v0": "sweep",
    "panoptes/SweepEasy-v0": "sweep-easy",
    "panoptes/Unbox-v0": "unbox",
    "panoptes/Stow-v0": "stow",
}
ENTRY_POINT = "panoptes.gym.env:PanoptesEnv"

__all__ = ["ENVIRONMENTS", "ExpertAgent", "register_environments"]


def _gymnasium():
    try:
        import gymnasium
    except ImportError as e:
        raise ImportError(f"panoptes.gym needs Gymnasium ({e}); install it with `pip install 'panoptes[gym]'`") from e
    return gymnasium


def register_environments() -> None:
    """Register every id of ``ENVIRONMENTS`` (again in a process that has them: a no-op)."""
    gymnasium = _gymnasium()
    for env_id, task in ENVIRONMENTS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point=ENTRY_POINT, kwargs={"task": task})


register_environments()
