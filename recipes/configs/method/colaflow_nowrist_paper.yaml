# CoLA-NoWrist as the paper describes it (see colaflow_paper.yaml): the paper's simulation configuration.
defaults:
  - /latent_flow@_here_: paper
  - _self_
id: colaflow_nowrist_paper
variant_of: colaflow
wrist: false
