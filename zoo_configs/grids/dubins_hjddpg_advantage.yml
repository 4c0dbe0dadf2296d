# dubins_hjddpg.yml's rows with advantage learning (advantage_learning: 0.9, the HJDQN quickstart's alpha; HJDDPG's
# gap is the target actor's action's lead over the sampled one). Screen behind it (experiments/probe_actor.py on the
# plain Scratch critic's first seed; benchmarks/results/probe_actor.json): the actor finds the critic's best turn
# (its Q within 0.002 of the best of 21 turns), while the critic gets the sign of the turn gap near the hazards
# right in 50%, 60% and 76% of the states at 20k, 40k steps and the end, and its validation violations grow with tau
# (the more of the actor's turns, the more violations). Same evaluation, seeds and recipe otherwise; fixed before
# any of its cells ran.
#   sb3-hjsafe grid zoo_configs/grids/dubins_hjddpg_advantage.yml
#   sb3-hjsafe report runs/grid/dubins_hjddpg_advantage
env: sb3_hjsafe/DubinsCarContinuous-v0
algo: hjddpg
seeds: [0, 1, 2]
training: [frozen]
modes: [critic]
checkpoint_freq: 20000
hyperparams: {advantage_learning: 0.9}
evaluate:
  episodes: 50
  tau: auto
  tau_tolerance: 0.95
  checkpoints: true
  starts: recoverable
  validation_side_by_side: 10
backbones:
  scratch_cnn:
    training: [finetuned]
  dinov2_cls:
    config: zoo_configs/dubins/hjddpg_pretrained.yml
resources: {cpus: 1, gpus: 0}
