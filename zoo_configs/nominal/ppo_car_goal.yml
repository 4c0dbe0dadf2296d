# The nominal agent of CarGoal: PPO on the privileged goal state (goal distance and bearing, the car's velocities
# and wheel speeds), rewarded for progress to the goal only, so it drives through hazards. Trained by rl-zoo3 itself
# (--gym-packages sb3_hjsafe registers the id):
#   python -m rl_zoo3.train --algo ppo --env sb3_hjsafe/BulletCarGoalState-v0 --gym-packages sb3_hjsafe \
#       -conf zoo_configs/nominal/ppo_car_goal.yml -f runs/cargoal_ppo --seed 0 --vec-env dummy
# The agent (runs/cargoal_ppo/ppo/sb3_hjsafe-BulletCarGoalState-v0_1/sb3_hjsafe-BulletCarGoalState-v0.zip) reads the
# "state" key of the camera env's observation: evaluate --nominal-keys state.
sb3_hjsafe/BulletCarGoalState-v0:
  n_timesteps: 200000
  policy: MlpPolicy
  n_envs: 8
  n_steps: 256
  batch_size: 256
  n_epochs: 10
  gamma: 0.99
  gae_lambda: 0.95
  learning_rate: 0.0003
  ent_coef: 0.01
  clip_range: 0.2
  policy_kwargs: "dict(net_arch=[64, 64])"
