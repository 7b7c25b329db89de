# Paper row: Neck Cameras baseline (the four head cameras around the neck; see panoptes/observations.py), Sweep task.
#   panoptes train --experiment experiments/sweep/neck.yaml
inherit: whole_body.yaml
observation: {variant: neck}
