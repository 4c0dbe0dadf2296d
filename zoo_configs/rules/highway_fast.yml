# highway-fast-v0's shipped rule: the agent reads the kinematics and the critic the frames of one Dict observation;
# a rejected action is replaced by the DQN's favourite among those the critic passes (fallback: preferred).
tau: auto
mode: critic
fallback: preferred
rescale_gaps: false
world_model: null
nominal_keys: [kinematics]
critic_keys: [image]
