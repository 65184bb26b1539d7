"""Pick the transport to the policy server by configuration: zenoh or gRPC.

A bridge keeps one :class:`TransportConfig` in its settings and calls
:func:`make_policy_client`; both clients have the same interface (``connect``, ``publish``,
``infer``, ``on_chunk`` / ``on_error`` / ``on_server``, ``latest_chunk``, ``close``)::

    transport:
      kind: grpc
      grpc_target: gpu-box:50051

The gRPC client needs the optional extra ``gendp-client[grpc]``.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any, Literal

import zenoh
from gendp_protocols import DEFAULT_MAX_BYTES, RAW, Compression
from pydantic import BaseModel, ConfigDict, Field

from gendp_client.policy_client import PolicyClient
from gendp_client.session import SessionConfig, open_session

DEFAULT_GRPC_TARGET = "127.0.0.1:50051"


class TransportConfig(BaseModel):
    """How a bridge reaches the policy server."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["zenoh", "grpc"] = "zenoh"
    grpc_target: str = DEFAULT_GRPC_TARGET
    """``host:port`` of the server's gRPC endpoint (``kind: grpc``)."""
    grpc_health_period_s: float = Field(default=0.25, gt=0)
    """How often the gRPC client checks the server's health (its ``on_server`` events)."""
    zenoh: SessionConfig = Field(default_factory=SessionConfig)
    """The zenoh session (``kind: zenoh``). Its ``tls_root_ca``/``tls_certificate``/
    ``tls_private_key`` are also the gRPC channel's TLS files (``kind: grpc``): one robot
    identity for both transports."""


class ZenohPolicyClient(PolicyClient):
    """A :class:`PolicyClient` that owns its zenoh session and closes it on :meth:`close`."""

    def __init__(self, session: zenoh.Session, robot_id: str, **kwargs: Any) -> None:
        super().__init__(session, robot_id, **kwargs)
        self._owned_session = session

    def close(self) -> None:
        super().close()
        try:
            self._owned_session.close()
        except Exception:  # already closed
            pass


def make_policy_client(
    config: TransportConfig,
    robot_id: str,
    accept_action_spaces: Iterable[str] | None = None,
    max_bytes: int = DEFAULT_MAX_BYTES,
    compression: Compression = RAW,
    **callbacks: Any,
) -> Any:
    """A connected-on-demand client for ``robot_id`` over ``config.kind``.

    Returns a :class:`ZenohPolicyClient` (owning a new session) or a
    :class:`gendp_client.grpc_client.GrpcPolicyClient`; ``callbacks`` are ``on_chunk``,
    ``on_error``, ``on_server``. Call ``connect()`` next, ``close()`` at the end.
    """
    unknown = set(callbacks) - {"on_chunk", "on_error", "on_server"}
    if unknown:
        raise TypeError(f"make_policy_client: unknown arguments {sorted(unknown)}")
    common = dict(
        accept_action_spaces=accept_action_spaces,
        max_bytes=max_bytes,
        compression=compression,
        **callbacks,
    )
    if config.kind == "grpc":
        from gendp_client.grpc_client import GrpcPolicyClient

        z = config.zenoh
        return GrpcPolicyClient(
            config.grpc_target,
            robot_id,
            health_period_s=config.grpc_health_period_s,
            tls_root_ca=z.tls_root_ca,
            tls_certificate=z.tls_certificate,
            tls_private_key=z.tls_private_key,
            **common,
        )
    return ZenohPolicyClient(open_session(config.zenoh), robot_id, **common)
