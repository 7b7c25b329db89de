# Paper row: ResNet-34 trained from scratch instead of the frozen CLIP ViT, Sweep task.
#   panoptes train --experiment experiments/sweep/resnet_scratch.yaml
inherit: whole_body.yaml
encoder: {name: resnet34-scratch, frozen: false, weights: null}
data: {feature_cache: false}
