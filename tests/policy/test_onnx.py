"""The ONNX Runtime backend agrees with torch."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from gendp_server.policy import load_checkpoint
from gendp_server.policy.testing import create_random_checkpoint


@pytest.mark.parametrize("preset", ["tiny"])
def test_onnx_backend_agrees_with_torch(tmp_path: Path, preset: str) -> None:
    d = create_random_checkpoint(tmp_path / "ck", preset=preset, num_points=40)
    x = torch.rand(2, 2, 40, 5) * 0.2
    ref = load_checkpoint(d, num_inference_steps=6).predict(x)
    onnx = load_checkpoint(d, num_inference_steps=6, backend="onnx")
    assert (d / "onnx" / "denoiser.onnx").is_file() and (d / "onnx" / "encoder.onnx").is_file()
    np.testing.assert_allclose(onnx.predict(x), ref, atol=2e-4)
    # a stale export (another model) is redone, not reused
    (d / "onnx" / "export.json").write_text('{"model_sha256": "other"}')
    again = load_checkpoint(d, num_inference_steps=6, backend="onnx")
    np.testing.assert_allclose(again.predict(x), ref, atol=2e-4)
    with pytest.raises(ValueError, match="backend"):
        load_checkpoint(d, backend="tensorrt")  # type: ignore[arg-type]


def test_onnx_backend_with_pointnet2_keeps_torch_encoder(tmp_path: Path) -> None:
    enc = {
        "kind": "pointnet2",
        "set_abstractions": [
            {"num_centres": 8, "radius": 0.05, "num_samples": 8, "mlp": [16, 32]},
            {"mlp": [32, 64]},
        ],
        "fc_dims": [64, 32],
    }
    d = create_random_checkpoint(tmp_path / "pn2", num_points=40, encoder=enc)
    x = torch.rand(1, 2, 40, 5) * 0.2
    ref = load_checkpoint(d, num_inference_steps=4).predict(x)
    got = load_checkpoint(d, num_inference_steps=4, backend="onnx").predict(x)
    assert not (d / "onnx" / "encoder.onnx").exists()
    np.testing.assert_allclose(got, ref, atol=2e-4)
