# highway-env's highway-fast-v0 under its own DQN (benchmarks/highway_fast_shield.py): tau chosen on 20 validation
# seeds as the fewest crashes that keep 90% of the agent's mean speed there (info["speed"] over every step), from
# the advantage-learning critics' grid in metres of margin; 50 test seeds; a crash ends the episode.
test_seed: 10000
test_episodes: 50
validation_seed: 20000
validation_episodes: 20
max_steps: 1000
starts: all
tau_criterion: speed
tau_tolerance: 0.9
tau_candidates: [-8.0, -4.0, -2.0, 0.0, 2.0, 4.0, 8.0, 12.0, 16.0, 20.0]
checkpoints: false
nominal_mode: deterministic
failure_key: crashed
success_key: null
