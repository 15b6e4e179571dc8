# Flow Policy (Zhang et al. 2025): DP3 encoder, conditional 1D UNet velocity network, one-step
# consistency flow matching on the raw normalised chunk. Options: colaflow.policies.flowpolicy.FlowPolicyConfig.
defaults:
  - /schema/method/flowpolicy@_here_   # every option, typed, with its default (--cfg job shows them)
  - _self_
id: flowpolicy
down_dims: [512, 1024, 2048]   # UNet channels per level, each >= 1 (the paper's widths; CPU runs pass smaller ones: docs/usage.md, "Comparison protocols")
