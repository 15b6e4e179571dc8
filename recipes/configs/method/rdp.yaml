# Reactive Diffusion Policy (Xue et al. 2025) with the wrist camera as the fast modality: asymmetric
# tokenizer (temporal conv encoder, continuous KL-VAE latent, GRU fast decoder) + latent diffusion
# slow policy on DP3's point-cloud feature. Options: colaflow.policies.rdp.RDPConfig.
defaults:
  - /schema/method/rdp@_here_   # every option, typed, with its default (--cfg job shows them)
  - _self_
id: rdp
use_vq: false                # RDP's default latent is the continuous KL-VAE (rdp_vq: the VQ flag)
wrist: true
down_dims: [512, 1024, 2048]   # UNet channels per level, each >= 1 (the paper's widths; CPU runs pass smaller ones: docs/usage.md, "Comparison protocols")
#  RDP's latent-diffusion config samples 100 steps (method.num_inference_steps=100); the comparison uses DDIM 10
