# Ablation CoLA-NoWrist (paper Sec. IV-E): no wrist camera; the decoder reads the latent only.
# The paper's simulation protocol and the main job's default. Options: colaflow.policies.colaflow.ColaFlowConfig.
defaults:
  - /schema/method/colaflow@_here_   # every option, typed, with its default (--cfg job shows them)
  - _self_
id: colaflow_nowrist
variant_of: colaflow
wrist: false
