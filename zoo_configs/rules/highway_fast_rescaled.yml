# highway-fast-v0 with the advantage-learning gaps undone before the switch, the agent's favourite as the fallback;
# its values are the plain HJ values, so it goes with zoo_configs/protocols/highway_fast_rescaled.yml (taus to 40 m).
tau: auto
mode: critic
fallback: preferred
rescale_gaps: true
world_model: null
nominal_keys: [kinematics]
critic_keys: [image]
