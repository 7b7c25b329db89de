# Paper row: w/o Camera Pose Encoding ablation (token width kept), Stow task.
#   panoptes train --experiment experiments/stow/no_pose.yaml
inherit: whole_body.yaml
pose: {name: none}
