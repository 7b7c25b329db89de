# Paper row: w/o Camera Pose Encoding ablation (token width kept), Sweep task.
#   panoptes train --experiment experiments/sweep/no_pose.yaml
inherit: whole_body.yaml
pose: {name: none}
