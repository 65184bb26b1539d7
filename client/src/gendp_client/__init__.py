"""gendp_client: zenoh session set-up, PolicyClient and action-chunk scheduling (no torch)."""

from gendp_client.policy_client import (
    INCOMPATIBLE_SERVER,
    IncompatibleServer,
    NoServer,
    PolicyClient,
    ServerError,
    check_compatible,
)
from gendp_client.scheduling import ActionScheduler, ChunkRequests, IncompatibleChunk
from gendp_client.session import (
    DEFAULT_PORT,
    SessionConfig,
    SessionConfigError,
    loopback,
    open_session,
)

__all__ = [
    "DEFAULT_PORT",
    "INCOMPATIBLE_SERVER",
    "ActionScheduler",
    "ChunkRequests",
    "IncompatibleChunk",
    "IncompatibleServer",
    "NoServer",
    "PolicyClient",
    "ServerError",
    "SessionConfig",
    "SessionConfigError",
    "check_compatible",
    "loopback",
    "open_session",
]
