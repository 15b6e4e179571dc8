# CoLA-Flow Policy (the paper's method): GRU latent action VAE + one-step flow in latent space,
# geometry-aware point-cloud conditioning, wrist-camera FiLM in the decoder. Every option, with its default:
# colaflow.policies.colaflow.ColaFlowConfig (method=colaflow_paper: the paper's flow, docs/findings.md "Flow defaults").
defaults:
  - /schema/method/colaflow@_here_   # every option, typed, with its default (--cfg job shows them)
  - _self_
id: colaflow
