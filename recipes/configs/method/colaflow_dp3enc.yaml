# Ablation CoLA-DP3Enc (paper Sec. IV-E): DP3's point-cloud encoder instead of the geometry-aware one.
id: colaflow_dp3enc
variant_of: colaflow
pcd_encoder: dp3
