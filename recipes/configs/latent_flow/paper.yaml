# The paper's latent-flow design as first built (Consistency-FM, raw cloud, identity FiLM heads).
objective: consistency
normalize_point_cloud: false
film_zero_init: true
cond_input: false
