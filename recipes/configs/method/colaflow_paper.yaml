# CoLA-Flow as the paper describes it (one-step Consistency-FM on per-dimension standardised latents,
# raw world-frame cloud, identity-initialised FiLM), with the wrist camera. Combine with +preset=paper
# for the paper's training protocol (docs/architecture.md, "Flow defaults"; docs/findings.md, "Flow matching is what makes the latent flow learn").
defaults:
  - /schema/method/colaflow@_here_   # every option, typed, with its default (--cfg job shows them)
  - /latent_flow@_here_: paper
  - _self_
id: colaflow_paper
variant_of: colaflow
