# GenDP paper settings: PointNet++ (SSG, no BN), U-Net [512, 1024, 2048], K = 4000,
# AdamW 1e-4 (0.95, 0.999) wd 1e-6, cosine with 500 warm-up steps, EMA 0.75, batch 64.
preset: gendp
num_steps: 100000
batch_size: 64
val_every: 1000
checkpoint_every: 5000
optim:
  lr: 1.0e-4
  warmup_steps: 500
fields:
  num_points: 4000
