# Paper row: RoboPanoptes (whole-body, 21 cameras, view-dependent pose encoding, blink training), Sweep task.
#   panoptes train --experiment experiments/sweep/whole_body.yaml
inherit: ../base.yaml
task: sweep
data: {path: data/sweep}
tracking: {experiment: panoptes-sweep}
