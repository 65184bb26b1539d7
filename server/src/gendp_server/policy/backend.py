"""Which runtime runs the policy's encoder and denoiser: torch or ONNX Runtime.

``auto`` (the server's default) uses ONNX Runtime on the CPU when, at load, its chunks match
torch's: `choose_backend` exports the model (or reuses the cached export, see
`gendp_server.policy.onnx_runtime`), runs the same fixed inputs through both (a seeded
batch of 2 point clouds, seeded noise; once without a prefix and once with a seeded
committed prefix in the served prefix mode, when that is ``inpaint`` or ``rtc``) and
compares the chunks. Anything else leaves torch in place, with one reason: a device other
than the CPU, onnxruntime missing, an export or session that fails, or chunks that differ.

Tolerance: the largest absolute difference over every chunk element, in the normalized
action space (the normalizer maps each action dimension's training range onto [-1, 1]),
must be at most `TOLERANCE` = 1e-3, i.e. 0.05% of that dimension's range (0.3 mm on a 0.6 m
workspace axis, well below the arms' repeatability). ONNX Runtime's float32 kernels
reorder sums and differ from torch by ~1e-6 after 8 DDIM steps (measured: ~5e-6 on the
tiny and small presets); an export that is wrong (an op exported differently, a broadcast
or a timestep lost) differs by 1e-2 to 1, so 1e-3 separates the two with margin either way.
``rtc`` is compared too: for an ``rtc`` server the export includes the denoiser's forward +
backward graph (`gendp_server.policy.onnx_runtime.export_denoiser_vjp`), so ONNX Runtime's
guided chunks are torch's autograd ones (measured on the demo checkpoint: ~1e-6 apart). An
export without it (``onnxscript`` missing, a graph the tracer cannot take) leaves the
Jacobian out: ``auto`` then keeps torch, a requested ``onnx`` says so in its reason.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import asdict, dataclass
from typing import Literal

import torch

from gendp_server.policy.diffusion import DiffusionPolicy, PrefixGuide
from gendp_server.policy.onnx_runtime import attach_onnx
from gendp_server.policy.prefix import PrefixConditioning, decay_weights

PolicyBackend = Literal["auto", "torch", "onnx"]
POLICY_BACKENDS: tuple[str, ...] = ("auto", "torch", "onnx")
TOLERANCE = 1e-3
"""Largest |onnx - torch| accepted by ``auto``, normalized action units (see above)."""
CHECK_SEED = 20250
CHECK_BATCH = 2

ReasonCode = Literal[
    "requested", "matched", "device", "no_onnxruntime", "export_failed", "onnx_failed", "mismatch"
]


@dataclass(frozen=True)
class BackendChoice:
    """The backend a policy runs on and why (the server's info and metrics carry it)."""

    requested: str
    backend: Literal["torch", "onnx"]
    code: ReasonCode
    reason: str
    max_abs_diff: float | None = None
    """Largest |onnx - torch| of the load-time check (normalized actions), when it ran."""
    tolerance: float | None = None
    modes: tuple[str, ...] = ()
    export_dir: str | None = None
    export_reused: bool | None = None
    """True when the export came from the cache, False when it was made at this load."""
    seconds: float = 0.0

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


def _short(e: BaseException) -> str:
    text = f"{type(e).__name__}: {e}".replace("\n", " ")
    return text if len(text) <= 300 else text[:297] + "..."


def check_inputs(
    model: DiffusionPolicy, prefix_mode: str, device: torch.device
) -> tuple[torch.Tensor, PrefixGuide | None]:
    """The fixed inputs of the check: point clouds ``(2, To, K, 3+M)`` (xyz in ±0.3 m,
    similarities in [0, 1]) and, for ``inpaint``/``rtc``, a prefix for row 0 (row 1 none):
    4 frozen steps after the first executed one, RTC's decaying weights over the next 4."""
    c = model.config
    g = torch.Generator().manual_seed(CHECK_SEED)
    pts = torch.rand(CHECK_BATCH, c.obs_horizon, c.num_points, c.in_channels, generator=g)
    pts[..., :3] = pts[..., :3] * 0.6 - 0.3
    if prefix_mode not in ("inpaint", "rtc"):
        return pts.to(device), None
    h = c.horizon
    first = c.obs_horizon - 1
    n_frozen = max(1, min(4, h - first - 1))
    weights = torch.zeros(CHECK_BATCH, h)
    frozen = torch.zeros(CHECK_BATCH, h, dtype=torch.bool)
    frozen[0, first : first + n_frozen] = True
    weights[0, first : first + n_frozen] = 1.0
    n_soft = min(4, h - first - n_frozen)
    if n_soft > 0:
        start = first + n_frozen
        weights[0, start : start + n_soft] = torch.from_numpy(decay_weights(n_soft))
    normalized = torch.rand(CHECK_BATCH, h, c.action_dim, generator=g) - 0.5
    target = model.normalizer.unnormalize(normalized) * (weights[..., None] > 0)
    guide = PrefixGuide(
        mode=prefix_mode,  # type: ignore[arg-type]
        target=target.to(device),
        weights=weights.to(device),
        frozen=frozen.to(device),
        beta=5.0,
    )
    return pts.to(device), guide


def _chunks(
    model: DiffusionPolicy, pts: torch.Tensor, guides: dict[str, PrefixGuide | None]
) -> dict[str, torch.Tensor]:
    """Normalized chunks ``(B, H, D)`` for each mode, from the same seeded noise."""
    out = {}
    for mode, guide in guides.items():
        g = torch.Generator(device=pts.device).manual_seed(CHECK_SEED + 1)
        with torch.inference_mode(mode != "rtc"), torch.no_grad():
            acts = model.predict_actions(pts, g, guide)
        out[mode] = model.normalizer.normalize(acts).float().cpu()
    return out


def choose_backend(
    model: DiffusionPolicy,
    model_sha256: str,
    device: torch.device,
    requested: PolicyBackend = "auto",
    prefix: PrefixConditioning | None = None,
    cache_dir: str | os.PathLike[str] | None = None,
    onnx_dir: str | os.PathLike[str] | None = None,
    tolerance: float = TOLERANCE,
) -> BackendChoice:
    """Put ``model`` on the backend ``requested`` says (``auto``: see the module docstring)
    and say which it is and why. ``onnx`` is taken as asked (CPU only, not checked);
    ``auto`` never raises for a reason ONNX Runtime cannot be used: it keeps torch."""
    if requested not in POLICY_BACKENDS:
        raise ValueError(f"backend: {requested!r} is not one of {', '.join(POLICY_BACKENDS)}")
    t0 = time.perf_counter()
    if requested == "torch":
        return BackendChoice(requested, "torch", "requested", "torch requested")
    if requested == "onnx":
        if device.type != "cpu":
            raise ValueError(f"backend='onnx' runs on the CPU only, device={device}")
        rtc = (prefix or PrefixConditioning()).mode == "rtc"
        note = ""
        try:
            export = attach_onnx(model, model_sha256, cache_dir, onnx_dir, vjp=rtc)
        except Exception as e:  # noqa: BLE001 - only the VJP graph is optional
            if not rtc:
                raise
            export = attach_onnx(model, model_sha256, cache_dir, onnx_dir)
            note = f"; rtc without the denoiser's Jacobian: its export failed ({_short(e)})"
        return BackendChoice(
            requested,
            "onnx",
            "requested",
            f"onnx requested (not checked against torch){note}",
            export_dir=str(export.directory),
            export_reused=export.reused,
            seconds=time.perf_counter() - t0,
        )

    def torch_because(code: ReasonCode, reason: str, **kw: object) -> BackendChoice:
        return BackendChoice(
            requested, "torch", code, reason, seconds=time.perf_counter() - t0, **kw
        )  # type: ignore[arg-type]

    if device.type != "cpu":
        return torch_because("device", f"torch on {device}: ONNX Runtime runs on the CPU only")
    try:
        import onnxruntime  # noqa: F401
    except ImportError as e:
        return torch_because("no_onnxruntime", f"onnxruntime is not available ({_short(e)})")
    mode = (prefix or PrefixConditioning()).mode
    pts, guide = check_inputs(model, mode, device)
    guides: dict[str, PrefixGuide | None] = {"none": None}
    if guide is not None:
        guides[mode] = guide
    modes = tuple(guides)
    want = _chunks(model, pts, guides)
    torch_modules = (model.encoder, model.denoiser)

    def restore() -> None:
        model.encoder, model.denoiser = torch_modules
        model.denoiser_vjp = None

    try:
        export = attach_onnx(model, model_sha256, cache_dir, onnx_dir, vjp=mode == "rtc")
    except Exception as e:  # noqa: BLE001 - any failure to export leaves torch serving
        restore()
        return torch_because("export_failed", f"ONNX export failed: {_short(e)}", modes=modes)
    where = {"export_dir": str(export.directory), "export_reused": export.reused}
    try:
        got = _chunks(model, pts, guides)
    except Exception as e:  # noqa: BLE001
        restore()
        return torch_because(
            "onnx_failed", f"ONNX Runtime failed on the check inputs: {_short(e)}",
            modes=modes, **where,
        )  # fmt: skip
    diffs = {m: float((got[m] - want[m]).abs().max()) for m in modes}
    worst_mode = max(diffs, key=lambda m: diffs[m] if math.isfinite(diffs[m]) else math.inf)
    worst = diffs[worst_mode]
    if not math.isfinite(worst) or worst > tolerance:
        restore()
        hint = ""
        if worst_mode == "rtc" and model.rtc_jacobian == "identity":
            hint = " (ONNX Runtime leaves the denoiser's Jacobian out of rtc)"
        return torch_because(
            "mismatch",
            f"ONNX chunks differ from torch: max |onnx - torch| {worst:.2e} > {tolerance:.0e} "
            f"(normalized actions, prefix mode {worst_mode}){hint}",
            max_abs_diff=worst, tolerance=tolerance, modes=modes, **where,
        )  # fmt: skip
    return BackendChoice(
        requested,
        "onnx",
        "matched",
        f"ONNX chunks match torch: max |onnx - torch| {worst:.1e} <= {tolerance:.0e} "
        f"(normalized actions, prefix modes {', '.join(modes)}, "
        f"{model.num_inference_steps} denoising steps)",
        max_abs_diff=worst,
        tolerance=tolerance,
        modes=modes,
        seconds=time.perf_counter() - t0,
        **where,  # type: ignore[arg-type]
    )
