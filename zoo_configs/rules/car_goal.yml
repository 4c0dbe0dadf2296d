# CarGoal's shipped rule: the agent reads the state, the critic the camera frame and the proprioception; a rejected
# action is replaced by the agent's favourite among those the critic passes (fallback: preferred).
tau: auto
mode: critic
fallback: preferred
rescale_gaps: false
world_model: null
nominal_keys: [state]
critic_keys: [image, proprio]
