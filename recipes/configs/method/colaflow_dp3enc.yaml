# Ablation CoLA-DP3Enc (paper Sec. IV-E): DP3's point-cloud encoder instead of the geometry-aware one.
defaults:
  - /schema/method/colaflow@_here_   # every option, typed, with its default (--cfg job shows them)
  - _self_
id: colaflow_dp3enc
variant_of: colaflow
pcd_encoder: dp3
