# The latent flow's measured defaults (docs/architecture.md, "Flow defaults"; evidence in
# docs/flow_diagnosis.md). Each line departs from the paper's design; the paper's own choices are
# latent_flow=paper (method=colaflow_paper / colaflow_nowrist_paper use it).
objective: flow_matching        # paper: consistency (one segment, stop-gradient, delta 0.01)
normalize_point_cloud: true     # paper: world-frame metres
film_zero_init: false           # paper: not stated; ours was identity-initialised heads
cond_input: true                # conditions also projected into the velocity net's token inputs
