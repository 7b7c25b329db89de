# Paper row: w/o Camera Pose Encoding ablation (token width kept), Unbox task.
#   panoptes train --experiment experiments/unbox/no_pose.yaml
inherit: whole_body.yaml
pose: {name: none}
