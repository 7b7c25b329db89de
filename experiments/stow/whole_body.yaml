# Paper row: RoboPanoptes (whole-body, 21 cameras, view-dependent pose encoding, blink training), Stow task.
#   panoptes train --experiment experiments/stow/whole_body.yaml
inherit: ../base.yaml
task: stow
data: {path: data/stow}
tracking: {experiment: panoptes-stow}
