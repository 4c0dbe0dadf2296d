# highway-fast-v0 for the rules that undo the advantage-learning gaps (zoo_configs/rules/highway_fast_rescaled.yml):
# the protocol of highway_fast.yml with taus of plain HJ values, margins of tens of metres on an open road.
test_seed: 10000
test_episodes: 50
validation_seed: 20000
validation_episodes: 20
max_steps: 1000
starts: all
tau_criterion: speed
tau_tolerance: 0.9
tau_candidates: [0.0, 4.0, 8.0, 12.0, 16.0, 20.0, 24.0, 28.0, 32.0, 40.0]
checkpoints: false
nominal_mode: deterministic
failure_key: crashed
success_key: null
