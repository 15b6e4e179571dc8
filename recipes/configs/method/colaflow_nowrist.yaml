# Ablation CoLA-NoWrist (paper Sec. IV-E): no wrist camera; the decoder reads the latent only.
id: colaflow_nowrist
variant_of: colaflow
wrist: false
