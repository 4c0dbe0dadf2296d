# CarGoal on PyBullet under its PPO agent (experiments/car_goal_filter.py --checkpoints): the critic among each run's
# checkpoints and tau among -8 to 0 chosen together on 20 validation episodes as the fewest violations that keep
# half the agent's goals per episode there; 50 test episodes of 300 steps.
test_seed: 10000
test_episodes: 50
validation_seed: 20000
validation_episodes: 20
max_steps: 300
starts: all
tau_criterion: successes
tau_tolerance: 0.5
tau_candidates: [-8.0, -4.0, -2.0, -1.0, -0.5, 0.0]
checkpoints: true
nominal_mode: deterministic
failure_key: failure
success_key: success
