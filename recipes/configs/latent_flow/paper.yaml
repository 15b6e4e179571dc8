# The paper's latent-flow design as first built (Consistency-FM, raw cloud, identity FiLM heads), over the
# shipped defaults of LatentFlowConfig (docs/architecture.md, "Flow defaults"); method=colaflow_paper and
# colaflow_nowrist_paper use it.
objective: consistency
normalize_point_cloud: false
film_zero_init: true
cond_input: false
