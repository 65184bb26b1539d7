# CPU demo: DP3 LayerNorm PointNet, U-Net [128, 256, 384], K = 1024.
preset: small
num_steps: 20000
batch_size: 32
val_every: 500
checkpoint_every: 2000
optim:
  lr: 3.0e-4
  warmup_steps: 500
fields:
  num_points: 1024
