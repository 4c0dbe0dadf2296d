# ManiSkill's G1 apple-in-bowl under its scripted nominal (experiments/maniskill_filter.py): tau chosen on 12
# validation episodes (seeds 20000-20011; its episodes are the slowest of the four tasks) as the fewest violations
# that keep half the script's success rate there, among 0 to 1 of the failure classifier's h; then 50 test episodes
# of 100 steps. The rule is the default one (zoo_configs/rules/auto_tau.yml): the script reads the simulator, the
# critic the whole observation (head-camera frames and joints).
test_seed: 10000
test_episodes: 50
validation_seed: 20000
validation_episodes: 12
max_steps: 100
starts: all
tau_criterion: success_rate
tau_tolerance: 0.5
tau_candidates: [0.0, 0.5, 1.0]
checkpoints: false
nominal_mode: deterministic
failure_key: failure
success_key: success
