# highway-fast-v0 with the critic's safest action as the fallback (the first rule measured there).
tau: auto
mode: critic
fallback: safest
rescale_gaps: false
world_model: null
nominal_keys: [kinematics]
critic_keys: [image]
