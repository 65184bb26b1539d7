{
  "base": "small",
  "num_steps": 3000,
  "references": "references",
  "fields": {
    "backbone": {
      "kind": "learned",
      "model": "backbone"
    },
    "num_points": 512,
    "pixel_stride": 2,
    "workspace": {
      "z": [
        0.003,
        0.5
      ]
    },
    "remove_robot_radius_m": 0.02,
    "gripper_points_per_arm": 48
  },
  "policy": {
    "num_points": 512,
    "encoder": {
      "kind": "dp3",
      "hidden_dims": [
        32,
        64,
        128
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
  "val_every": 400,
  "checkpoint_every": 1000,
  "mixed_precision": "bf16",
  "optim": {
    "lr": 0.001,
    "warmup_steps": 200
  }
}