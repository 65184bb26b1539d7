"""A checkpoint loaded for inference: `load_checkpoint` -> `LoadedPolicy`."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from gendp_server.fields.config import FieldsConfig
from gendp_server.fields.references import FORMAT_VERSION as REFERENCES_FORMAT_VERSION
from gendp_server.fields.references import ReferenceDescriptors
from gendp_server.policy.backend import BackendChoice, PolicyBackend, choose_backend
from gendp_server.policy.checkpoint import (
    CONFIG_FILE,
    FORMAT,
    MODEL_FILE,
    CheckpointConfig,
    CheckpointError,
    read_checkpoint_config,
    read_safetensors,
    validate_fields_config,
)
from gendp_server.policy.config import ActionSpace, PolicyConfig
from gendp_server.policy.diffusion import DiffusionPolicy, Generators, PrefixGuide
from gendp_server.policy.normalizer import LinearNormalizer
from gendp_server.policy.prefix import PrefixConditioning, PrefixTarget


class LoadedPolicy:
    """A checkpoint ready for inference.

    ``predict(point_inputs (B, To, K, 3+M)) -> (B, H, D) float32`` in data units (the full
    chunk; executed actions are ``[obs_horizon-1, obs_horizon-1+n_action_steps)``).
    Sampling noise: with ``noise_keys`` (one string per row, e.g. the robot, episode and
    frame a chunk answers) and ``noise="per_request"``, each row's noise comes from a
    generator seeded by ``(seed, key)`` alone, so a chunk does not depend on which other
    requests came before it or share its batch (`noise_seed`); otherwise from one generator
    seeded at load time, so a fresh load gives a reproducible sequence of chunks. The
    policy's sizes (``action_dim``, ``horizon``, ...)
    are copied from ``config.policy`` at load time.
    """

    def __init__(
        self,
        config: CheckpointConfig,
        model: DiffusionPolicy,
        device: torch.device,
        references: tuple[list[str], np.ndarray] | None,
        path: Path,
        seed: int = 0,
        prefix: PrefixConditioning | None = None,
        backend: BackendChoice | None = None,
        noise: NoiseMode = "per_request",
    ) -> None:
        if noise not in ("per_request", "shared"):
            raise ValueError(f"noise: {noise!r} is not 'per_request' or 'shared'")
        self.config = config
        self.seed = int(seed)
        self.noise: NoiseMode = noise
        """``per_request``: `predict` seeds each row from its noise key when given one;
        ``shared``: one generator seeded at load for every chunk."""
        self.backend = backend or BackendChoice("torch", "torch", "requested", "torch requested")
        """The runtime of the encoder and denoiser and why (`gendp_server.policy.backend`)."""
        self.prefix = prefix or PrefixConditioning()
        """How a committed prefix is honoured (``none``, ``inpaint``, ``rtc``)."""
        self.model = model
        self.device = device
        self.path = path
        self.reference_names: list[str] = references[0] if references else []
        self.references: np.ndarray | None = references[1] if references else None
        """(M, C) float32 reference descriptors, row i for ``reference_names[i]``."""
        self.generator = torch.Generator(device=device).manual_seed(seed)
        p = config.policy
        self.policy_config: PolicyConfig = p
        self.action_space: ActionSpace = p.action_space
        self.action_dim: int = p.action_dim
        self.horizon: int = p.horizon
        self.obs_horizon: int = p.obs_horizon
        self.n_action_steps: int = p.n_action_steps
        self.num_points: int = p.num_points
        self.dt: float = p.dt
        self.obs_interval_s: float = p.obs_interval_s
        self.cameras: list[str] = list(config.cameras)
        self.image_size: tuple[int, int] = (int(config.image_size[0]), int(config.image_size[1]))

    @property
    def num_inference_steps(self) -> int:
        return self.model.num_inference_steps

    def set_num_inference_steps(self, n: int) -> None:
        self.model.set_num_inference_steps(n)

    def reference_descriptors(self) -> ReferenceDescriptors | None:
        """The checkpoint's reference descriptors with their metadata, or None."""
        if self.references is None or self.config.references is None:
            return None
        info = self.config.references
        meta = dict(info.metadata or {})
        meta.setdefault("format_version", REFERENCES_FORMAT_VERSION)
        meta["names"] = list(self.reference_names)
        meta.setdefault("descriptor_space", info.descriptor_space)
        return ReferenceDescriptors.from_metadata(meta, self.references)

    def fields_config(self) -> FieldsConfig | None:
        """The fields settings the training inputs were made with (None when not stored);
        a ``learned`` backbone named by a relative path is found in the checkpoint."""
        cfg = validate_fields_config(self.config.fields)
        if cfg is not None and cfg.backbone.kind == "learned" and cfg.backbone.model:
            model = Path(cfg.backbone.model)
            if not model.is_absolute():
                backbone = cfg.backbone.model_copy(update={"model": str(Path(self.path) / model)})
                cfg = cfg.model_copy(update={"backbone": backbone})
        return cfg

    def predict(
        self,
        point_inputs: torch.Tensor | np.ndarray,
        generator: torch.Generator | None = None,
        prefixes: list[PrefixTarget | None] | None = None,
        noise_keys: list[str] | None = None,
    ) -> np.ndarray:
        """``(B, To, K, 3+M)`` -> ``(B, H, D)`` float32 actions in data units.

        ``noise_keys`` (one per row; used when ``self.noise`` is ``per_request`` and no
        ``generator`` is given): row i's noise is seeded by ``noise_seed(self.seed, key)``.

        ``prefixes`` (one per row, None for a robot that sent none): committed prefixes on
        the chunk's grid (`gendp_server.policy.prefix.align_prefix`), honoured as
        ``self.prefix.mode`` says; without any, sampling is exactly as before."""
        x = torch.as_tensor(point_inputs, dtype=torch.float32).to(self.device)
        guide = self._guide(prefixes, x.shape[0])
        grad = guide is not None and guide.mode == "rtc"
        gen: Generators = generator or self.generator
        if generator is None and noise_keys is not None and self.noise == "per_request":
            if len(noise_keys) != x.shape[0]:
                raise ValueError(f"noise_keys: {len(noise_keys)} for a batch of {x.shape[0]}")
            gen = [
                torch.Generator(device=self.device).manual_seed(noise_seed(self.seed, k))
                for k in noise_keys
            ]
        with torch.inference_mode(not grad), torch.no_grad():
            out = self.model.predict_actions(x, gen, guide)
        return out.float().cpu().numpy()

    def _guide(self, prefixes: list[PrefixTarget | None] | None, b: int) -> PrefixGuide | None:
        if self.prefix.mode == "none" or not prefixes or all(p is None for p in prefixes):
            return None
        if len(prefixes) != b:
            raise ValueError(f"prefixes: {len(prefixes)} for a batch of {b}")
        h, d = self.horizon, self.action_dim
        target = np.zeros((b, h, d), np.float32)
        weights = np.zeros((b, h), np.float32)
        frozen = np.zeros((b, h), bool)
        for i, p in enumerate(prefixes):
            if p is None:
                continue
            if p.actions.shape != (h, d):
                raise ValueError(f"prefixes[{i}]: shape {p.actions.shape} != ({h}, {d})")
            target[i], weights[i], frozen[i] = p.actions, p.weights, p.frozen
        return PrefixGuide(
            mode=self.prefix.mode,
            target=torch.from_numpy(target).to(self.device),
            weights=torch.from_numpy(weights).to(self.device),
            frozen=torch.from_numpy(frozen).to(self.device),
            beta=self.prefix.beta,
        )

    def executed(self, chunk: np.ndarray) -> np.ndarray:
        """The executed part ``(..., n_action_steps, D)`` of a full chunk ``(..., H, D)``."""
        s = self.obs_horizon - 1
        return chunk[..., s : s + self.n_action_steps, :]


NoiseMode = Literal["per_request", "shared"]


def noise_seed(seed: int, key: str) -> int:
    """A 63-bit generator seed from the server's ``seed`` and a request's ``key`` (stable
    across processes and platforms, unlike ``hash``)."""
    digest = hashlib.blake2b(f"{int(seed)}\x00{key}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") >> 1


def _check_weights(path: Path, model: DiffusionPolicy, state: dict[str, torch.Tensor]) -> None:
    """Raise `CheckpointError` unless ``state`` has exactly the keys and shapes of ``model``."""
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    wrong = sorted(
        f"{k} {tuple(state[k].shape)} != {tuple(v.shape)}"
        for k, v in expected.items()
        if k in state and state[k].shape != v.shape
    )
    parts = []
    if missing:
        parts.append(f"missing {missing[:5]}{'...' if len(missing) > 5 else ''}")
    if unexpected:
        parts.append(f"unexpected {unexpected[:5]}{'...' if len(unexpected) > 5 else ''}")
    if wrong:
        parts.append(f"shape mismatch {wrong[:5]}")
    if parts:
        raise CheckpointError(
            path, "weights do not match the architecture in config.json: " + "; ".join(parts)
        )


def _read_references(d: Path, cfg: CheckpointConfig) -> tuple[list[str], np.ndarray] | None:
    if cfg.references is None:
        return None
    info = cfg.references
    state, _ = read_safetensors(d / info.file, info.sha256)
    arr = state.get("descriptors")
    if arr is None or tuple(arr.shape) != (len(info.names), info.dim):
        raise CheckpointError(
            d / info.file,
            f"descriptors shape {None if arr is None else tuple(arr.shape)} != "
            f"({len(info.names)}, {info.dim})",
        )
    return list(info.names), arr.float().numpy()


def load_checkpoint(
    path: str | os.PathLike[str],
    device: str | torch.device = "cpu",
    num_inference_steps: int | None = None,
    seed: int = 0,
    backend: PolicyBackend = "torch",
    onnx_dir: str | os.PathLike[str] | None = None,
    prefix: PrefixConditioning | None = None,
    cache_dir: str | os.PathLike[str] | None = None,
    noise: NoiseMode = "per_request",
) -> LoadedPolicy:
    """Load a checkpoint directory for inference (EMA weights, eval mode, on ``device``).

    Verifies the sha256 of every weight file, the config schema and that the weights match
    the architecture key by key. ``backend="onnx"`` (CPU only) runs the denoiser (and the
    DP3 encoder) in ONNX Runtime; ``"auto"`` does so only when, checked now, its chunks
    match torch's, and keeps torch otherwise (`gendp_server.policy.backend.choose_backend`;
    ``LoadedPolicy.backend`` says which and why). The export is cached in ``cache_dir``
    (default ``~/.cache/gendp``, else a temporary directory; never beside the checkpoint)
    or kept in ``onnx_dir`` when given. ``prefix``: how committed prefixes are honoured
    (default ``inpaint``; see `gendp_server.policy.prefix`). ``seed`` and ``noise``: how
    sampling noise is seeded (`LoadedPolicy`).
    """
    if backend not in ("auto", "torch", "onnx"):
        raise ValueError(f"backend: {backend!r} is not 'auto', 'torch' or 'onnx'")
    d = Path(path)
    cfg = read_checkpoint_config(d)
    state, meta = read_safetensors(d / MODEL_FILE, cfg.model_sha256)
    if meta.get("format") != FORMAT:
        raise CheckpointError(d / MODEL_FILE, f"metadata format={meta.get('format')!r}")
    try:
        model = DiffusionPolicy(cfg.policy, LinearNormalizer.from_dict(cfg.normalizer))
    except (ValueError, KeyError) as e:
        raise CheckpointError(d / CONFIG_FILE, f"normalizer/policy: {e}") from e
    _check_weights(d / MODEL_FILE, model, state)
    model.load_state_dict(state, strict=True)
    refs = _read_references(d, cfg)
    try:
        validate_fields_config(cfg.fields)
    except ValueError as e:
        raise CheckpointError(d / CONFIG_FILE, str(e)) from e
    dev = torch.device(device)
    model.to(dev).eval()
    if num_inference_steps is not None:
        try:
            model.set_num_inference_steps(num_inference_steps)
        except ValueError as e:
            raise ValueError(f"num_inference_steps: {e}") from e
    choice = choose_backend(
        model, cfg.model_sha256, dev, backend, prefix, cache_dir=cache_dir, onnx_dir=onnx_dir
    )
    return LoadedPolicy(
        cfg, model, dev, refs, d, seed=seed, prefix=prefix, backend=choice, noise=noise
    )
