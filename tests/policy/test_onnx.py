"""The ONNX Runtime backend agrees with torch; ``auto`` uses it only when it does.

Exports are cached outside the checkpoint, keyed by the weights' sha256, the policy config
and the exporter/runtime versions; ``auto`` checks the export against torch at load and
keeps torch, with its reason, when it differs, fails or cannot run.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch
from gendp_server.policy import load_checkpoint
from gendp_server.policy.backend import TOLERANCE
from gendp_server.policy.diffusion import DdimPlan
from gendp_server.policy.onnx_runtime import VJP_FILE, _OrtModule, writable_cache_dir
from gendp_server.policy.prefix import PrefixConditioning, PrefixTarget, decay_weights
from gendp_server.policy.testing import create_random_checkpoint


def _listing(d: Path) -> dict[str, float]:
    return {str(p.relative_to(d)): p.stat().st_mtime for p in d.rglob("*")}


@pytest.mark.parametrize("preset", ["tiny"])
def test_onnx_backend_agrees_with_torch(tmp_path: Path, preset: str) -> None:
    d = create_random_checkpoint(tmp_path / "ck", preset=preset, num_points=40)
    cache = tmp_path / "cache"
    before = _listing(d)
    x = torch.rand(2, 2, 40, 5) * 0.2
    ref = load_checkpoint(d, num_inference_steps=6).predict(x)
    onnx = load_checkpoint(d, num_inference_steps=6, backend="onnx", cache_dir=cache)
    assert onnx.backend.backend == "onnx" and onnx.backend.export_reused is False
    export = Path(onnx.backend.export_dir or "")
    assert export.parent == cache / "onnx"
    assert (export / "denoiser.onnx").is_file() and (export / "encoder.onnx").is_file()
    assert _listing(d) == before  # nothing written beside the checkpoint
    np.testing.assert_allclose(onnx.predict(x), ref, atol=2e-4)
    # a stale or broken export (another model, a truncated file) is redone, not reused
    meta = json.loads((export / "export.json").read_text())
    (export / "export.json").write_text(json.dumps({**meta, "key": {"model_sha256": "other"}}))
    again = load_checkpoint(d, num_inference_steps=6, backend="onnx", cache_dir=cache)
    assert again.backend.export_reused is False
    np.testing.assert_allclose(again.predict(x), ref, atol=2e-4)
    (export / "denoiser.onnx").write_bytes(b"truncated")
    again = load_checkpoint(d, num_inference_steps=6, backend="onnx", cache_dir=cache)
    assert again.backend.export_reused is False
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
    pol = load_checkpoint(d, num_inference_steps=4, backend="onnx", cache_dir=tmp_path / "c")
    assert not (Path(pol.backend.export_dir or "") / "encoder.onnx").exists()
    np.testing.assert_allclose(pol.predict(x), ref, atol=2e-4)


@pytest.mark.parametrize("prediction_type", ["epsilon", "sample"])
def test_auto_picks_onnx_when_it_matches_and_reuses_the_export(
    tmp_path: Path, prediction_type: str
) -> None:
    d = create_random_checkpoint(
        tmp_path / "ck", num_points=40, noise={"prediction_type": prediction_type}
    )
    cache = tmp_path / "cache"
    first = load_checkpoint(d, num_inference_steps=6, backend="auto", cache_dir=cache)
    b = first.backend
    assert (b.requested, b.backend, b.code) == ("auto", "onnx", "matched"), b
    assert isinstance(first.model.denoiser, _OrtModule)
    assert b.modes == ("none", "inpaint")  # the default prefix mode is checked too
    assert b.max_abs_diff is not None and b.max_abs_diff <= TOLERANCE and b.tolerance == TOLERANCE
    assert b.export_reused is False and "match" in b.reason
    export = Path(b.export_dir or "")
    stamp = (export / "denoiser.onnx").stat().st_mtime_ns
    second = load_checkpoint(d, num_inference_steps=6, backend="auto", cache_dir=cache)
    assert second.backend.backend == "onnx" and second.backend.export_reused is True
    assert second.backend.export_dir == str(export)
    assert (export / "denoiser.onnx").stat().st_mtime_ns == stamp  # not rewritten
    assert [p.name for p in (cache / "onnx").iterdir()] == [export.name]  # no temp left
    x = torch.rand(2, 2, 40, 5) * 0.2
    ref = load_checkpoint(d, num_inference_steps=6).predict(x)
    np.testing.assert_allclose(second.predict(x), ref, atol=2e-4)


def test_auto_falls_back_to_torch_on_a_mismatch(tmp_path: Path, monkeypatch) -> None:
    d = create_random_checkpoint(tmp_path / "ck", num_points=40)
    forward = _OrtModule.forward

    def off(self: _OrtModule, *args: torch.Tensor) -> torch.Tensor:
        out = forward(self, *args)
        return out + 0.01 if "sample" in self.input_names else out

    monkeypatch.setattr(_OrtModule, "forward", off)
    pol = load_checkpoint(d, num_inference_steps=6, backend="auto", cache_dir=tmp_path / "c")
    b = pol.backend
    assert (b.backend, b.code) == ("torch", "mismatch"), b
    assert b.max_abs_diff is not None and b.max_abs_diff > TOLERANCE
    assert "differ" in b.reason and f"{b.max_abs_diff:.2e}" in b.reason
    assert not isinstance(pol.model.denoiser, _OrtModule)
    assert not isinstance(pol.model.encoder, _OrtModule)  # both modules are torch again
    x = torch.rand(1, 2, 40, 5) * 0.2
    ref = load_checkpoint(d, num_inference_steps=6).predict(x)
    np.testing.assert_array_equal(pol.predict(x), ref)


@pytest.mark.parametrize("prediction_type", ["epsilon", "sample"])
def test_auto_runs_rtc_on_onnx_through_the_exported_backward_graph(
    tmp_path: Path, prediction_type: str
) -> None:
    """An rtc server's export carries the denoiser's forward + backward graph: ONNX
    Runtime's guided chunks are torch autograd's, so ``auto`` picks it. An export made
    earlier without that graph (an inpaint server's) is made again with it."""
    d = create_random_checkpoint(
        tmp_path / "ck", num_points=40, noise={"prediction_type": prediction_type}
    )
    cache = tmp_path / "c"
    plain = load_checkpoint(d, num_inference_steps=4, backend="auto", cache_dir=cache)
    assert plain.backend.backend == "onnx" and plain.model.rtc_jacobian == "identity"
    assert not (Path(plain.backend.export_dir or "") / VJP_FILE).exists()
    rtc = PrefixConditioning("rtc")
    pol = load_checkpoint(d, num_inference_steps=4, backend="auto", cache_dir=cache, prefix=rtc)
    b = pol.backend
    assert (b.backend, b.code, b.modes) == ("onnx", "matched", ("none", "rtc")), b
    assert b.export_reused is False and b.export_dir == plain.backend.export_dir
    assert (Path(b.export_dir or "") / VJP_FILE).is_file()
    assert pol.model.rtc_jacobian == "exported"
    assert b.max_abs_diff is not None and b.max_abs_diff <= TOLERANCE
    # the same guided chunks as torch's autograd, on a prefix of its own
    ref = load_checkpoint(d, num_inference_steps=4, backend="torch", prefix=rtc)
    assert ref.model.rtc_jacobian == "autograd"
    x = torch.rand(2, 2, 40, 5) * 0.2
    h, dim = ref.horizon, ref.action_dim
    w = np.zeros(h, np.float32)
    w[1:4], w[4:7] = 1.0, decay_weights(3)
    acts = (0.05 * np.cos(np.arange(h)[:, None] + np.arange(dim)[None])).astype(np.float32)
    pt = PrefixTarget(acts * (w[:, None] > 0), w, w == 1)
    want = ref.predict(x, generator=torch.Generator().manual_seed(3), prefixes=[pt, None])
    got = pol.predict(x, generator=torch.Generator().manual_seed(3), prefixes=[pt, None])
    np.testing.assert_allclose(got, want, atol=2e-4)
    again = load_checkpoint(d, num_inference_steps=4, backend="auto", cache_dir=cache, prefix=rtc)
    assert again.backend.export_reused is True and again.model.rtc_jacobian == "exported"


def test_rtc_without_its_backward_graph(tmp_path: Path, monkeypatch) -> None:
    """When the backward graph cannot be exported, ``auto`` keeps torch for rtc (with the
    reason) and a requested ``onnx`` runs rtc without the Jacobian, saying so."""
    from gendp_server.policy import onnx_runtime

    def fail(*_: object, **__: object) -> None:
        raise RuntimeError("no tracer today")

    monkeypatch.setattr(onnx_runtime, "export_denoiser_vjp", fail)
    d = create_random_checkpoint(tmp_path / "ck", num_points=40)
    rtc = PrefixConditioning("rtc")
    auto = load_checkpoint(d, num_inference_steps=4, backend="auto", cache_dir=tmp_path / "a",
                           prefix=rtc)  # fmt: skip
    assert (auto.backend.backend, auto.backend.code) == ("torch", "export_failed")
    assert "no tracer today" in auto.backend.reason and auto.model.rtc_jacobian == "autograd"
    onnx = load_checkpoint(d, num_inference_steps=4, backend="onnx", cache_dir=tmp_path / "o",
                           prefix=rtc)  # fmt: skip
    assert onnx.backend.backend == "onnx" and onnx.model.rtc_jacobian == "identity"
    assert "without the denoiser's Jacobian" in onnx.backend.reason


def test_auto_falls_back_without_onnxruntime_or_when_export_fails(
    tmp_path: Path, monkeypatch
) -> None:
    d = create_random_checkpoint(tmp_path / "ck", num_points=40)
    with monkeypatch.context() as m:
        m.setitem(sys.modules, "onnxruntime", None)  # import onnxruntime raises ImportError
        pol = load_checkpoint(d, num_inference_steps=2, backend="auto", cache_dir=tmp_path / "c")
    assert (pol.backend.backend, pol.backend.code) == ("torch", "no_onnxruntime")
    assert "onnxruntime" in pol.backend.reason

    def broken(*args: object, **kwargs: object) -> None:
        raise RuntimeError("unsupported operator")

    monkeypatch.setattr(torch.onnx, "export", broken)
    pol = load_checkpoint(d, num_inference_steps=2, backend="auto", cache_dir=tmp_path / "c")
    assert (pol.backend.backend, pol.backend.code) == ("torch", "export_failed")
    assert "unsupported operator" in pol.backend.reason
    assert not isinstance(pol.model.denoiser, _OrtModule)


def test_auto_is_torch_on_cuda_without_a_check(tmp_path: Path) -> None:
    if not torch.cuda.is_available():
        pytest.skip("no CUDA device")
    d = create_random_checkpoint(tmp_path / "ck", num_points=40)
    pol = load_checkpoint(d, "cuda", backend="auto", cache_dir=tmp_path / "c")
    assert (pol.backend.backend, pol.backend.code) == ("torch", "device")
    assert not (tmp_path / "c").exists()


def test_read_only_checkpoint_and_unwritable_cache(tmp_path: Path, monkeypatch) -> None:
    """A read-only checkpoint is never written to; a cache that cannot be written falls back
    to a per-user directory in the system's temporary directory."""
    d = create_random_checkpoint(tmp_path / "ck", num_points=40)
    before = _listing(d)
    modes = {p: p.stat().st_mode for p in [d, *d.rglob("*")]}
    for p in [*d.rglob("*"), d]:
        p.chmod(0o555 if p.is_dir() else 0o444)
    sys_tmp = tmp_path / "sys-tmp"
    sys_tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(sys_tmp))
    not_a_dir = tmp_path / "a-file"
    not_a_dir.write_text("")
    try:
        assert writable_cache_dir(not_a_dir / "cache").parent == sys_tmp
        pol = load_checkpoint(d, num_inference_steps=2, backend="auto", cache_dir=not_a_dir / "c")
        assert pol.backend.backend == "onnx", pol.backend
        uid = os.getuid()
        assert Path(pol.backend.export_dir or "").parent == sys_tmp / f"gendp-cache-{uid}" / "onnx"
        assert _listing(d) == before
    finally:
        for p, mode in modes.items():
            p.chmod(mode)


def test_ddim_loop_is_diffusers_step_bit_for_bit(tmp_path: Path) -> None:
    """The precomputed DDIM plan (no scheduler call, no host sync per step) gives exactly
    what diffusers' ``DDIMScheduler.step`` gives, for both prediction types."""
    for pt in ("epsilon", "sample"):
        d = create_random_checkpoint(tmp_path / pt, num_points=40, noise={"prediction_type": pt})
        m = load_checkpoint(d, num_inference_steps=8).model
        cond = m.encode(torch.rand(2, 2, 40, 5))
        got = m.sample(cond, torch.Generator().manual_seed(0))
        assert isinstance(m.ddim_plan(cond.device), DdimPlan)
        sched = m.inference_scheduler
        x = torch.randn(got.shape, generator=torch.Generator().manual_seed(0))
        sched.set_timesteps(8)
        with torch.no_grad():
            for t in sched.timesteps:
                x = sched.step(m.denoiser(x, t, cond), t, x).prev_sample
        assert torch.equal(got, x), pt
