# Flow Policy (Zhang et al. 2025): DP3 encoder, conditional 1D UNet velocity network, one-step
# consistency flow matching on the raw normalised chunk. Options: colaflow.policies.flowpolicy.FlowPolicyConfig.
id: flowpolicy
name: flowpolicy
down_dims: [128, 256, 512]   # CPU budget: the paper's widths / 4 (see paper:)
paper:
  down_dims: [512, 1024, 2048]
