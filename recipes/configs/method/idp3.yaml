# iDP3 (Ze et al. 2024, humanoid): iDP3's multi-stage point encoder (128) + state MLP, conditional
# 1D UNet, DDPM (50 steps) with sample prediction, 10-step DDIM. Options: colaflow.policies.idp3.IDP3Config.
defaults:
  - /schema/method/idp3@_here_   # every option, typed, with its default (--cfg job shows them)
  - _self_
id: idp3
encoder: idp3
encoder_out: 128
num_train_timesteps: 50
down_dims: [256, 512, 1024]   # UNet channels per level, each >= 1 (the paper's widths; CPU runs pass smaller ones: docs/usage.md, "Comparison protocols")
