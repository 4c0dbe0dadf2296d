# HighwayFollow under its PID (experiments/highway_follow_seeds.py): tau chosen on 20 validation seeds as the fewest
# collisions that keep 90% of the PID's return there (the distance travelled), among 0 to 8 m of margin; 50 test
# seeds of 200 steps; a collision ends the episode. The rule is the default one (zoo_configs/rules/auto_tau.yml).
test_seed: 10000
test_episodes: 50
validation_seed: 20000
validation_episodes: 20
max_steps: 200
starts: all
tau_criterion: return
tau_tolerance: 0.9
tau_candidates: [0.0, 1.0, 2.0, 4.0, 6.0, 8.0]
checkpoints: false
nominal_mode: deterministic
failure_key: crashed
success_key: null
# the env's own default, said here since sb3-hjsafe evaluate runs the package's envs through failures otherwise
env_kwargs: {terminate_on_failure: true}
