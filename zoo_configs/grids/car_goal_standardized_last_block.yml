# CarGoal's DINOv2-S CLS critic (56 px) with its last block trained at a tenth of the head's rate (the paper's
# fine-tuning on CPU terms) on standardised tokens (standardize_tokens, fitted with the pre-trained top's statistics
# on the replay buffer's first transitions before the first gradient step, and fixed): the frozen DINOv2-S row of
# car_goal_standardized.yml with its last block trained, the lever that gave ManiSkill's DINOv2-S row the task's
# fewest violations (maniskill_standardized_last_block.yml). Otherwise unchanged: the recipe
# (zoo_configs/cargoal/hjdqn_pretrained.yml, the true margin, 60,000 steps), the task's shipped protocol and rule
# around the PPO agent (car_goal_pretrained.yml says how it is trained), three seeds. Fixed before any of its cells
# ran.
#   sb3-hjsafe grid zoo_configs/grids/car_goal_standardized_last_block.yml
#   sb3-hjsafe report runs/grid/car_goal_standardized_last_block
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
  validation_side_by_side: 10   # ten validation episodes at a time, one batched decision: the same episodes, faster
backbones:
  dinov2_cls:
    config: zoo_configs/cargoal/hjdqn_pretrained.yml
    hyperparams:
      policy_kwargs:
        net_arch: [256, 256]
        activation_fn: LeakyReLU
        features_extractor_kwargs: {standardize_tokens: true}
resources: {cpus: 1, gpus: 0}
