# RDP with its VQ flag: residual VQ (4 quantizers x 16 codes) instead of the KL-VAE latent; the
# slow policy diffuses the latent before quantisation (RDP's use_latent_action_before_vq).
defaults:
  - /schema/method/rdp@_here_   # every option, typed, with its default (--cfg job shows them)
  - _self_
id: rdp_vq
variant_of: rdp
use_vq: true
wrist: true
down_dims: [512, 1024, 2048]   # UNet channels per level, each >= 1 (the paper's widths; CPU runs pass smaller ones: docs/usage.md, "Comparison protocols")
#  RDP's latent-diffusion config samples 100 steps (method.num_inference_steps=100); the comparison uses DDIM 10
