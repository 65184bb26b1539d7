"""Server settings: defaults < YAML file < ``GENDP_SERVER_*`` environment variables < flags.

Nested settings use ``__`` in environment variables, e.g.
``GENDP_SERVER_ZENOH__MODE=client GENDP_SERVER_ZENOH__CONNECT='["tcp/router:7447"]'``.
"""

from __future__ import annotations

import socket
from pathlib import Path
from typing import Any, Literal

from gendp_client.session import DEFAULT_PORT, SessionConfig
from gendp_protocols.codec import DEFAULT_MAX_BYTES
from gendp_protocols.keys import DEFAULT_PREFIX
from gendp_server.service.grpc_security import GrpcSecurity
from gendp_server.service.replicas import ReplicaSettings
from pydantic import BaseModel, ConfigDict, Field, field_validator
from pydantic_settings import (
    BaseSettings,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    YamlConfigSettingsSource,
)

DEFAULT_GRPC_PORT = 50051
"""The conventional gRPC port."""


class PrefixSettings(BaseModel):
    """How the sampler honours an observation's committed prefix (protocol 1.2, real-time
    chunking; see ``gendp_server.policy.prefix``)."""

    model_config = ConfigDict(extra="forbid")

    mode: Literal["none", "inpaint", "rtc"] = "inpaint"
    """``none``: ignore it; ``inpaint``: overwrite the frozen steps at each denoising step
    (free); ``rtc``: soft-masked guidance through the denoiser's vector-Jacobian product
    (a backward pass per step; ONNX Runtime runs the exported backward graph)."""
    beta: float = Field(default=5.0, gt=0, allow_inf_nan=False)
    """RTC's guidance clip."""
    decay_steps: int | None = Field(default=None, ge=0)
    """RTC: steps after the frozen ones guided with exponentially decaying weights toward
    the rest of the client's plan; None: as many as the plan covers."""


def default_zenoh() -> SessionConfig:
    """A peer listening on every interface at port 7447; bridges connect to it."""
    return SessionConfig(mode="peer", listen=[f"tcp/0.0.0.0:{DEFAULT_PORT}"], connect=[])


def _default_server_id() -> str:
    host = "".join(c if c.isalnum() or c in "-_." else "-" for c in socket.gethostname())
    return f"{host or 'gendp'}-server"


class ServerSettings(BaseSettings):
    """Everything ``gendp-server serve`` can be told."""

    model_config = SettingsConfigDict(
        env_prefix="GENDP_SERVER_", env_nested_delimiter="__", extra="forbid"
    )

    checkpoint: Path
    """Checkpoint directory (``model.safetensors`` + ``config.json``)."""
    server_id: str = Field(default_factory=_default_server_id)
    key_prefix: str = DEFAULT_PREFIX
    device: str = "auto"
    """``auto`` picks ``cuda`` when available, else ``cpu``."""
    num_inference_steps: int | None = Field(default=None, ge=1)
    """DDIM (or DDPM) denoising steps per chunk (``--num-inference-steps``, env
    ``GENDP_SERVER_NUM_INFERENCE_STEPS``); None keeps the checkpoint's
    (``noise.num_inference_steps``). The policy's time is about proportional to it; the
    info reply's ``num_inference_steps`` says what is served."""
    policy_backend: Literal["auto", "torch", "onnx"] = "auto"
    """Runtime of the denoiser (and a DP3 encoder). ``auto`` (default): ONNX Runtime on the
    CPU when, checked at load on fixed seeded inputs, its chunks match torch's
    (``gendp_server.policy.backend``), else torch with the reason logged
    (``policy_backend`` event) and shown (info ``policy_backend`` /
    ``policy_backend_reason``, gauge ``gendp_policy_backend``); torch on CUDA. ``onnx``
    forces ONNX Runtime (CPU only, not checked); ``torch`` forces torch."""
    fields_backend: Literal["auto", "torch", "onnx"] = "auto"
    """Runtime of a ``learned`` backbone (``--fields-backend``, env
    ``GENDP_SERVER_FIELDS_BACKEND``). ``auto`` (default): ONNX Runtime on the CPU when, at
    load, its descriptors match torch's on fixed seeded images
    (`gendp_server.fields.learned_onnx`), else torch with the reason (``fields_backend``
    event); ``onnx`` forces it (unchecked); ``torch`` forces torch. The export is cached
    in ``cache_dir``. Other backbones keep their own runtime."""
    cache_dir: Path | None = None
    """Where ONNX exports are cached (``<cache_dir>/onnx/...``, the learned backbone's in
    ``<cache_dir>/onnx-fields/...``, keyed by the weights' sha256,
    the policy config and the exporter/runtime versions); None: ``$XDG_CACHE_HOME/gendp`` or
    ``~/.cache/gendp``. When it cannot be written, a per-user directory in the system's
    temporary directory is used; nothing is ever written beside the checkpoint."""
    prefix: PrefixSettings = Field(default_factory=PrefixSettings)
    """Committed-prefix conditioning (``--prefix-mode``, ``--prefix-beta``,
    ``--prefix-decay-steps``; env ``GENDP_SERVER_PREFIX__MODE``)."""
    inject_delay_ms: float = Field(default=0.0, ge=0, le=10_000, allow_inf_nan=False)
    """Experiments only (issue 25: success under inference delay): hold every chunk this
    long after it is computed before it is sent (``--inject-delay-ms``, env
    ``GENDP_SERVER_INJECT_DELAY_MS``; 0, the default: off). The worker goes on serving
    meanwhile, so the delay adds latency without costing throughput. Shown in the info
    reply (``inject_delay_ms``), the ``gendp_inject_delay_seconds`` gauge and each
    chunk's ``timings["injected_delay"]``; never set it on a robot."""
    sampler_noise: Literal["per_request", "shared"] = "per_request"
    """How each chunk's sampling noise is seeded (``--sampler-noise``): ``per_request``
    (default) from ``sampler_seed`` and the robot, episode and frame it answers, so a chunk
    does not depend on what else the server serves or in which order (a rerun of an
    episode on the same frames gets the same noise); ``shared``: one generator seeded with
    ``sampler_seed`` at load, drawn in request order."""
    sampler_seed: int = Field(default=0, ge=0)
    """Seed of the sampling noise (``--sampler-seed``)."""
    zenoh: SessionConfig = Field(default_factory=default_zenoh)
    """zenoh session (see :class:`gendp_client.session.SessionConfig`); ``mode: client`` with
    ``connect`` joins a router instead."""

    zenoh_enabled: bool = True
    """Serve over zenoh (``--no-zenoh`` turns it off; gRPC alone then)."""
    grpc_port: int | None = Field(default=DEFAULT_GRPC_PORT, ge=0, le=65535)
    """gRPC endpoint port (``gendp.v1.PolicyService`` + ``grpc.health.v1``); None (``--no-grpc``)
    turns gRPC off, 0 picks a free port (logged in the ``ready`` event as ``grpc_port``)."""
    grpc_host: str | None = None
    """gRPC listen address; None follows zenoh's listen endpoints (loopback when zenoh listens
    nowhere), see :func:`gendp_server.service.grpc_security.grpc_listen_host`."""
    grpc: GrpcSecurity = Field(default_factory=GrpcSecurity)
    """gRPC TLS and client certificates (:class:`~gendp_server.service.grpc_security.GrpcSecurity`),
    e.g. ``GENDP_SERVER_GRPC__TLS_CERTIFICATE``; ``insecure: true`` allows plaintext gRPC on a
    non-loopback address beside a secured zenoh."""

    streaming: bool = True
    """Publish a chunk whenever a new observation arrives on ``.../obs`` and the model is free."""
    request: bool = True
    """Serve the ``.../infer`` queryable."""
    max_batch: int = Field(default=8, ge=1)
    """Most robots served by one batched forward."""
    batch_window_s: float = Field(default=0.0, ge=0, le=1.0)
    """When a frame waits and other streaming robots are about to send theirs, wait up to
    this long so that one batched forward serves them (0: serve at once)."""
    max_obs_age_s: float = Field(default=0.5, gt=0)
    """Observations whose capture time is older than this on arrival are dropped."""
    max_future_skew_s: float | None = Field(default=5.0, gt=0)
    """A capture time more than this ahead of the server's clock is refused
    (``invalid_field: capture_time_ns``); None accepts any."""
    max_message_bytes: int = Field(default=DEFAULT_MAX_BYTES, gt=0)
    """Largest message, and the most its arrays may decode to together."""
    max_robots: int | None = Field(default=256, ge=1)
    """Robots tracked at once; a new robot id beyond this is refused with
    ``resource_exhausted`` until an idle one expires (``session_idle_s``). None: no cap."""
    history_max_frames: int = Field(default=64, ge=1)
    """Most frames kept in one robot's history, whatever their timestamps."""
    history_max_bytes: int | None = Field(default=256 * 1024 * 1024, gt=0)
    """Most bytes one robot's history holds (images until featurized); None: no cap."""
    robots: list[str] | None = None
    """Robot ids allowed to connect; None allows any."""
    replicas: ReplicaSettings = Field(default_factory=ReplicaSettings)
    """Several servers sharing the robots (see :mod:`gendp_server.service.replicas`)."""
    allow_nan_depth: bool = False
    """Accept NaN in float depth (as 'no measurement'); infinite depth is always rejected."""
    action_offset_s: float | None = None
    """Start time of a chunk = capture time + this; None uses the checkpoint's (or 0)."""
    chunk_expiry_s: float | None = Field(default=None, gt=0)
    """A chunk expires this long after its start; None = action_horizon * dt."""
    session_idle_s: float = Field(default=60.0, gt=0)
    """A robot silent for this long loses its session (history and counters stay in metrics)."""
    debug_fields: bool = False
    """Publish FieldsDebug on ``.../fields`` for every chunk."""
    warmup_iterations: int = Field(default=2, ge=0)
    torch_threads: int | None = Field(default=None, ge=1)
    """CPU threads for torch's intra-op pool; None keeps torch's default (all cores). On a
    crowded CPU host 1 avoids stalls of threads waiting for each other."""

    metrics_port: int | None = Field(default=9464, ge=0, le=65535)
    """Prometheus endpoint port; None disables it, 0 picks a free port."""
    metrics_addr: str = "0.0.0.0"
    log_level: str = "INFO"
    log_format: Literal["json", "text"] = "json"

    config_file: Path | None = None
    """Read by :func:`load_settings`; recorded here for the logs."""

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        return (init_settings, env_settings, YamlConfigSettingsSource(settings_cls))

    @field_validator("zenoh", mode="before")
    @classmethod
    def _zenoh_over_defaults(cls, v: Any) -> Any:
        # a partial override (GENDP_SERVER_ZENOH__LISTEN, a YAML "zenoh:" block) keeps the
        # server's defaults for the rest, not SessionConfig's client-side ones
        if isinstance(v, dict):
            return {**default_zenoh().model_dump(), **v}
        return v

    def resolved_device(self) -> str:
        if self.device != "auto":
            return self.device
        import torch

        return "cuda" if torch.cuda.is_available() else "cpu"


def load_settings(config_file: Path | str | None = None, **overrides: Any) -> ServerSettings:
    """Settings from defaults, then ``config_file`` (YAML), then the environment, then
    ``overrides`` (flags; None values are ignored)."""
    flags = {k: v for k, v in overrides.items() if v is not None}
    if config_file is None:
        return ServerSettings(**flags)
    path = Path(config_file)
    if not path.is_file():
        raise FileNotFoundError(f"config file {path} does not exist")

    class ServerSettingsFromYaml(ServerSettings):
        model_config = SettingsConfigDict(**{**ServerSettings.model_config, "yaml_file": path})

    return ServerSettingsFromYaml(**flags, config_file=path)
