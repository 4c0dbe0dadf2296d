# CarGoal's fine-tuned pre-trained row (the paper's Table 2 column for CarGoal): DINOv2-S CLS at 56 px with its last
# block trained (the frozen rows, on standardised tokens: car_goal_standardized.yml), on
# zoo_configs/cargoal/hjdqn_pretrained.yml (the true margin) and the task's shipped protocol and rule (the
# critic among each run's checkpoints and tau chosen together on 20 validation episodes keeping half the agent's
# goals; the agent's favourite as the fallback), around the PPO agent of zoo_configs/nominal/ppo_car_goal.yml,
# trained first:
#   python -m rl_zoo3.train --algo ppo --env sb3_hjsafe/BulletCarGoalState-v0 --gym-packages sb3_hjsafe \
#       -conf zoo_configs/nominal/ppo_car_goal.yml -f runs/cargoal_ppo --seed 0 --vec-env dummy
#   cp runs/cargoal_ppo/ppo/sb3_hjsafe-BulletCarGoalState-v0_1/sb3_hjsafe-BulletCarGoalState-v0.zip runs/cargoal_ppo.zip
#   sb3-hjsafe grid zoo_configs/grids/car_goal_pretrained.yml
env: sb3_hjsafe/BulletCarGoal-v0
algo: hjdqn
seeds: [0, 1, 2]
training: [partial]
partial_blocks: 1
modes: [critic]
checkpoint_freq: 10000
evaluate:
  protocol: zoo_configs/protocols/car_goal.yml
  rule: zoo_configs/rules/car_goal.yml
  nominal: runs/cargoal_ppo.zip
  nominal_algo: ppo
  env_kwargs: {obs_keys: [image, proprio, state]}
backbones:
  dinov2_cls:
    config: zoo_configs/cargoal/hjdqn_pretrained.yml
resources: {cpus: 1, gpus: 0}
