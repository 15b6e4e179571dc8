# VQ-Flow (paper Sec. IV-D ablation): VQ-VAE latent with a per-segment MLP encoder + CoLA-Flow's
# flow, velocity network and point-cloud conditioning (the same latent_flow options as CoLA-Flow, so
# only the latent differs). Options: colaflow.policies.vqflow.VQFlowConfig.
defaults:
  - /latent_flow@_here_: measured
  - _self_
id: vqflow
codebook_size: 256
wrist: false
