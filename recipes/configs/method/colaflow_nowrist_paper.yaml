# CoLA-NoWrist as the paper describes it (see colaflow_paper.yaml): the paper's simulation configuration.
defaults:
  - /schema/method/colaflow@_here_   # every option, typed, with its default (--cfg job shows them)
  - /latent_flow@_here_: paper
  - _self_
id: colaflow_nowrist_paper
variant_of: colaflow
wrist: false
