# The Dubins car's evaluation protocol, the quickstart's: tau is chosen on 20 validation episodes (seeds
# 20000-20019) as the fewest violations that keep 95% of the PID's success there; then 50 test episodes (seeds
# 10000-10049), both from starts outside the true BRS. (The pre-trained grid also chooses the checkpoint.)
#   sb3-hjsafe evaluate --model RUN/model.zip --env sb3_hjsafe/DubinsCar-v0 --protocol zoo_configs/protocols/dubins.yml
#       --rule zoo_configs/rules/auto_tau.yml
test_seed: 10000
test_episodes: 50
validation_seed: 20000
validation_episodes: 20
max_steps: 500
starts: recoverable
tau_criterion: success_rate
tau_tolerance: 0.95
tau_candidates: [0.0, 0.05, 0.1, 0.2, 0.3]
checkpoints: false
nominal_mode: deterministic
failure_key: failure
success_key: success
