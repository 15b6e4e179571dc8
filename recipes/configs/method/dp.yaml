# Diffusion Policy (Chi et al. 2023), CNN: global RGB (random 76x76 crop of 84x84 in training,
# centre crop at inference), GroupNorm ResNet-18 + state, conditional 1D UNet predicting epsilon,
# DDPM training, 10-step DDIM. Options: colaflow.policies.dp.DiffusionPolicyConfig.
defaults:
  - /schema/method/dp@_here_   # every option, typed, with its default (--cfg job shows them)
  - _self_
id: dp
image_key: pixels
crop_size: 76
down_dims: [512, 1024, 2048]   # UNet channels per level, each >= 1 (the paper's widths; CPU runs pass smaller ones: docs/usage.md, "Comparison protocols")
#  DP's own sampler is 100 DDPM steps (method.num_inference_steps=100); the comparison uses DDIM 10
