# The ManiSkill humanoid apple-in-bowl task (sb3_hjsafe/G1PlaceAppleInBowl-v0, a software Vulkan driver where there
# is no GPU): the margin is the h(z) of a failure classifier on the head camera and the joints (trained on the
# critic's backbone options, zoo_configs/classifier.yml's entry for the task); HJDDPG critics,
# critic-only around the env's pick-and-place script; three seeds.
#   sb3-hjsafe grid zoo_configs/grids/maniskill.yml
env: sb3_hjsafe/G1PlaceAppleInBowl-v0
algo: hjddpg
seeds: [0, 1, 2]
n_timesteps: 15000
modes: [critic]
dataset:
  episodes: 240
  noise: 0.05
  seed: 100000
hyperparams:
  margin: {classifier: "{classifier}"}
evaluate:
  episodes: 50
  tau: auto
  tau_candidates: [0, 0.5, 1.0]
  tau_criterion: success_rate
  tau_tolerance: 0.5
  max_steps: 100
backbones:
  scratch_cnn:
    training: [finetuned]
resources: {cpus: 1, gpus: 0}
