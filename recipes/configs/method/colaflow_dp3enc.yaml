# Ablation CoLA-DP3Enc (paper Sec. IV-E): DP3's point-cloud encoder instead of the geometry-aware one.
defaults:
  - /latent_flow@_here_: measured
  - _self_
id: colaflow_dp3enc
variant_of: colaflow
pcd_encoder: dp3
