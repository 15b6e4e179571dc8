# DP3 (Ze et al. 2024): DP3 point encoder (64) + state MLP, conditional 1D UNet, DDPM training
# with sample prediction, 10-step DDIM. Options: colaflow.policies.diffusion3d.DP3Config.
id: dp3
name: dp3
encoder: dp3
down_dims: [128, 256, 512]   # CPU budget: the paper's widths / 4 (see paper:)
paper:                       # DP3's own values of the options changed above
  down_dims: [512, 1024, 2048]
