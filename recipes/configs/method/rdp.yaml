# Reactive Diffusion Policy (Xue et al. 2025) with the wrist camera as the fast modality: asymmetric
# tokenizer (temporal conv encoder, continuous KL-VAE latent, GRU fast decoder) + latent diffusion
# slow policy on DP3's point-cloud feature. Options: colaflow.policies.rdp.RDPConfig.
id: rdp
name: rdp
use_vq: false                # RDP's default latent is the continuous KL-VAE (rdp_vq: the VQ flag)
wrist: true
down_dims: [128, 256, 512]   # CPU budget: the paper's widths / 4 (see paper:)
paper:
  down_dims: [512, 1024, 2048]
  num_inference_steps: 100   # RDP's latent-diffusion config; the comparison uses DDIM 10
