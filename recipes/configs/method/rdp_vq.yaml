# RDP with its VQ flag: residual VQ (4 quantizers x 16 codes) instead of the KL-VAE latent; the
# slow policy diffuses the latent before quantisation (RDP's use_latent_action_before_vq).
id: rdp_vq
name: rdp
use_vq: true
wrist: true
down_dims: [128, 256, 512]   # CPU budget: the paper's widths / 4 (see paper:)
paper:
  down_dims: [512, 1024, 2048]
  num_inference_steps: 100
