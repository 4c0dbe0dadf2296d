# WM-R for Dubins: a random-init ResNet (size S, 256-d) trained end to end with the predictor and the decoder's
# reconstruction loss (weight 30, foreground pixels weighted 5x, VICReg variance term), images only as in the paper's Dubins
# setting. DINO-WM's frameskip 5: over 5 steps the car's motion is visible, so the encoder must carry its position
# and heading. Train it on a dataset that covers the states the HJ critic will see:
#   sb3-hjsafe collect --output datasets/dubins_broad --episodes 100 --noise 0.5 --env-kwargs start_box=3.0 start_in_failure=true
#   sb3-hjsafe train-wm --dataset datasets/dubins_broad --config zoo_configs/dubins/world_model_wmr.yml --output runs/wm/wmr
preset: cpu
backbone: wmr
history: 3
frameskip: 5
proprio_embed_dim: 0
recon_weight: 30.0
epochs: 3
batch_size: 32
val_fraction: 0.1
seed: 0
checkpoint_every: 500
eval_horizons: [1, 5]
