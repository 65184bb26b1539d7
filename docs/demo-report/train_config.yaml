{
  "base": "small",
  "num_steps": 1400,
  "references": "/tmp/ci1/reports/demo/references",
  "fields": {
    "backbone": {
      "kind": "rgb"
    },
    "num_points": 512,
    "pixel_stride": 2
  },
  "policy": {
    "num_points": 512,
    "encoder": {
      "kind": "dp3",
      "hidden_dims": [
        64,
        128,
        256
      ],
      "out_dim": 64
    },
    "denoiser": {
      "down_dims": [
        64,
        128,
        256
      ],
      "step_embed_dim": 64
    },
    "noise": {
      "prediction_type": "sample",
      "num_inference_steps": 8
    }
  },
  "batch_size": 64,
  "val_every": 250,
  "checkpoint_every": 1000,
  "optim": {
    "lr": 0.001,
    "warmup_steps": 200
  }
}