# VQ-Flow (paper Sec. IV-D ablation): VQ-VAE latent with a per-segment MLP encoder + CoLA-Flow's
# flow, velocity network and point-cloud conditioning (the same LatentFlowConfig options and defaults as
# CoLA-Flow, so only the latent differs). Options: colaflow.policies.vqflow.VQFlowConfig.
defaults:
  - /schema/method/vqflow@_here_   # every option, typed, with its default (--cfg job shows them)
  - _self_
id: vqflow
codebook_size: 256
wrist: false
