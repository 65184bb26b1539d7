# Tests and smoke runs: trains in seconds on a CPU.
preset: tiny
num_steps: 400
batch_size: 16
val_every: 100
val_batches: 2
checkpoint_every: 200
log_every: 10
optim:
  lr: 1.0e-3
  warmup_steps: 20
