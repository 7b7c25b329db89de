"""The policy runtime: the rollout loop (runner), the observation assembler (observer) and the fault
injector (faults), written once against the robot protocols in ``panoptes.interfaces``."""
