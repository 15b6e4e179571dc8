# DP3 (Ze et al. 2024): DP3 point encoder (64) + state MLP, conditional 1D UNet, DDPM training
# with sample prediction, 10-step DDIM. Options: colaflow.policies.dp3.DP3Config.
defaults:
  - /schema/method/dp3@_here_   # every option, typed, with its default (--cfg job shows them)
  - _self_
id: dp3
encoder: dp3
down_dims: [512, 1024, 2048]   # UNet channels per level, each >= 1 (the paper's widths; CPU runs pass smaller ones: docs/usage.md, "Comparison protocols")
