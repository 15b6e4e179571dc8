# Ablation CoLA-NoWrist (paper Sec. IV-E): no wrist camera; the decoder reads the latent only.
# The paper's simulation protocol and the main job's default. Flow options: latent_flow/measured.yaml.
defaults:
  - /latent_flow@_here_: measured
  - _self_
id: colaflow_nowrist
variant_of: colaflow
wrist: false
