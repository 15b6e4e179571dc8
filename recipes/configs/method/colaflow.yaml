# CoLA-Flow Policy (the paper's method): GRU latent action VAE + one-step consistency flow in latent
# space, geometry-aware point-cloud conditioning, wrist-camera FiLM in the decoder.
# Options: colaflow.policies.colaflow.ColaFlowConfig (defaults there; paper values where given).
id: colaflow
