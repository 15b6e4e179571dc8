# CoLA-Flow Policy (the paper's method): GRU latent action VAE + one-step flow in latent space,
# geometry-aware point-cloud conditioning, wrist-camera FiLM in the decoder. The flow options come from
# latent_flow/measured.yaml (method=colaflow_paper keeps the paper's). Options: colaflow.policies.colaflow.ColaFlowConfig.
defaults:
  - /latent_flow@_here_: measured
  - _self_
id: colaflow
