# Paper row: RoboPanoptes (whole-body, 21 cameras, view-dependent pose encoding, blink training), Unbox task.
#   panoptes train --experiment experiments/unbox/whole_body.yaml
inherit: ../base.yaml
task: unbox
data: {path: data/unbox}
tracking: {experiment: panoptes-unbox}
