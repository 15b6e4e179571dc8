# VQ-Flow (paper Sec. IV-D ablation): VQ-VAE latent with a per-segment MLP encoder + CoLA-Flow's
# consistency flow, velocity network and point-cloud conditioning. Options: colaflow.policies.vqflow.VQFlowConfig.
id: vqflow
codebook_size: 256
wrist: false
