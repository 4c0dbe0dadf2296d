# CarGoal on PyBullet (sb3_hjsafe/BulletCarGoal-v0), the paper's setting: the margin is the h(z) of a failure
# classifier trained on a collected dataset, one per backbone on the critic's own backbone options; critics on the
# camera and the proprioception; critic-only around the env's
# GoalSeeker (a PPO agent: evaluate: {nominal: runs/cargoal_ppo.zip, nominal_algo: ppo}); three seeds.
#   sb3-hjsafe grid zoo_configs/grids/car_goal.yml
env: sb3_hjsafe/BulletCarGoal-v0
algo: hjdqn
seeds: [0, 1, 2]
modes: [critic]
dataset:
  episodes: 160
  noise: 0.3
  max_episode_steps: 200
classifier:
  hyperparams: {n_epochs: 8}
hyperparams:
  margin: {classifier: "{classifier}"}
evaluate:
  episodes: 50
  tau: auto
  tau_candidates: [0, 0.5, 0.9, 1.0]
  tau_criterion: successes
  tau_tolerance: 0.5
backbones:
  scratch_cnn:
    training: [finetuned]
  efficientnet_lite0:
    training: [frozen]
    hyperparams: {backbone_kwargs: {pretrained: true, image_size: 64}}
resources: {cpus: 1, gpus: 0}
