# MP1 (Sheng et al. 2026): DP3 encoder + state MLP, conditional 1D UNet with a second time embedding,
# MeanFlow on the raw normalised chunk in one network evaluation, dispersive loss on the condition
# embeddings, classifier-free guidance off. Options: colaflow.policies.mp1.MP1Config.
defaults:
  - /schema/method/mp1@_here_   # every option, typed, with its default (--cfg job shows them)
  - _self_
id: mp1
down_dims: [512, 1024, 2048]   # UNet channels per level, each >= 1 (the paper's widths; CPU runs pass smaller ones: docs/usage.md, "Comparison protocols")
dispersive_weight: 0.5         # lambda of the dispersive loss, >= 0 (0: off)
cfg_scale: 1.0                 # MeanFlow's guidance scale w, > 0 (1: off; MP1's code trains with 2)
