"""Every registry panoptes defines. Built-in entries live in the modules listed with each registry
and are imported on the first look-up, together with entry-point plugins (``panoptes.<name>``)."""

from __future__ import annotations

from panoptes.registry import Registry

robots = Registry("robots", "robot", builtins=("panoptes.robot.robopanoptes",))
encoders = Registry(
    "encoders",
    "encoder",
    builtins=(
        "panoptes.encoders.clip",
        "panoptes.encoders.dino",
        "panoptes.encoders.resnet",
        "panoptes.encoders.efficientnet_lite",
        "panoptes.encoders.tiny",
        "panoptes.encoders.release_vit",
    ),
)
pose_encodings = Registry("pose_encodings", "pose encoding", builtins=("panoptes.pose.encodings",))
observations = Registry("observations", "observation variant", builtins=("panoptes.observations",))
noise_schedulers = Registry("noise_schedulers", "noise scheduler", builtins=("panoptes.policy.schedulers",))
tasks = Registry("tasks", "task", builtins=("panoptes.sim.tasks",))
# Scripted demonstrators, keyed by a task's ``name`` (the task class's: variants such as sweep-easy share
# the sweep expert). Each entry is ``(task, rng) -> ScriptedExpert``. Experts import tasks, never the
# reverse, so a plugin task brings its own expert through the entry-point group ``panoptes.experts``.
experts = Registry("experts", "expert", builtins=("panoptes.sim.experts",))
policies = Registry("policies", "policy architecture", builtins=("panoptes.policy.archs",))
# Callbacks ``train`` adds from the config, built by ``(cfg, run_dir) -> Callback``; the closed-loop one
# runs the simulator, a room above training, so training finds it here instead of importing it.
training_callbacks = Registry("training_callbacks", "training callback", builtins=("panoptes.sim.closed_loop",))


def registries() -> dict[str, Registry]:
    return {
        r.name: r
        for r in (
            robots,
            encoders,
            pose_encodings,
            observations,
            noise_schedulers,
            tasks,
            experts,
            policies,
            training_callbacks,
        )
    }
