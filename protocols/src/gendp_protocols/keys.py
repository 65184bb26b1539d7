"""zenoh key expressions of protocol v1, under a configurable prefix (default ``gendp``)."""

from __future__ import annotations

from dataclasses import dataclass

DEFAULT_PREFIX = "gendp"
_FORBIDDEN = set("/*$?#")
MAX_ID_LENGTH = 128
"""Longest robot or server id: one chunk of a key expression."""


def _check_id(kind: str, value: str) -> str:
    """The one id rule: what fits in a single zenoh key chunk, no wildcards, printable,
    1 to :data:`MAX_ID_LENGTH` characters. Raises ValueError saying why."""
    if not isinstance(value, str) or not value:
        raise ValueError(f"{kind} must be a non-empty string")
    if len(value) > MAX_ID_LENGTH:
        raise ValueError(f"{kind} has {len(value)} characters, more than {MAX_ID_LENGTH}")
    if any(c in _FORBIDDEN for c in value) or not value.isprintable():
        raise ValueError(
            f"{kind} {value[:40]!r} must be printable and free of '/', '*', '$', '?', '#'"
        )
    return value


def check_robot_id(robot_id: str) -> str:
    """``robot_id`` if it is a valid robot id (one key chunk); ValueError otherwise."""
    return _check_id("robot id", robot_id)


@dataclass(frozen=True)
class Keys:
    """Builds every key expression the system uses.

    >>> Keys().obs("aloha-1")
    'gendp/robots/aloha-1/obs'
    """

    prefix: str = DEFAULT_PREFIX

    def __post_init__(self) -> None:
        if not self.prefix or self.prefix.startswith("/") or self.prefix.endswith("/"):
            raise ValueError(f"key prefix {self.prefix!r} must not be empty or start/end with '/'")

    def _robot(self, robot_id: str, leaf: str) -> str:
        return f"{self.prefix}/robots/{_check_id('robot id', robot_id)}/{leaf}"

    def obs(self, robot_id: str) -> str:
        """Bridge -> server: Observation."""
        return self._robot(robot_id, "obs")

    def actions(self, robot_id: str) -> str:
        """Server -> bridge: ActionChunk."""
        return self._robot(robot_id, "actions")

    def errors(self, robot_id: str) -> str:
        """Server -> bridge: Error."""
        return self._robot(robot_id, "errors")

    def infer(self, robot_id: str) -> str:
        """Queryable on the server: Observation in, ActionChunk or Error out."""
        return self._robot(robot_id, "infer")

    def fields(self, robot_id: str) -> str:
        """Server -> debug viewers: FieldsDebug (off by default)."""
        return self._robot(robot_id, "fields")

    def server_info(self, server_id: str) -> str:
        """Queryable on the server: ServerInfo."""
        return f"{self.prefix}/servers/{_check_id('server id', server_id)}/info"

    def alive_server(self, server_id: str) -> str:
        return f"{self.prefix}/alive/servers/{_check_id('server id', server_id)}"

    def alive_robot(self, robot_id: str) -> str:
        """Liveliness token of one robot's zenoh client, declared by each ``PolicyClient``
        for its lifetime. A server ends the robot's transport claim when it disappears
        (the client closed, or its session did), so the robot may come back over gRPC at
        once."""
        return f"{self.prefix}/alive/robots/{_check_id('robot id', robot_id)}"

    # Wildcards, for servers and viewers.
    def all_obs(self) -> str:
        return f"{self.prefix}/robots/*/obs"

    def all_infer(self) -> str:
        return f"{self.prefix}/robots/*/infer"

    def all_server_info(self) -> str:
        return f"{self.prefix}/servers/*/info"

    def all_alive_servers(self) -> str:
        return f"{self.prefix}/alive/servers/*"

    def all_alive_robots(self) -> str:
        return f"{self.prefix}/alive/robots/*"

    def robot_id_of(self, key: str) -> str:
        """The robot id inside a ``{prefix}/robots/{id}/...`` key."""
        head = f"{self.prefix}/robots/"
        if not key.startswith(head):
            raise ValueError(f"key {key!r} is not under {head!r}")
        return key[len(head) :].split("/", 1)[0]

    def alive_robot_id_of(self, key: str) -> str:
        """The robot id of a ``{prefix}/alive/robots/{id}`` liveliness key; ValueError when
        the key is not one or names no valid robot id."""
        head = f"{self.prefix}/alive/robots/"
        if not key.startswith(head):
            raise ValueError(f"key {key!r} is not under {head!r}")
        return check_robot_id(key[len(head) :])

    def server_id_of(self, key: str) -> str:
        """The server id at the end of a liveliness or info key."""
        parts = key.split("/")
        if "servers" not in parts:
            raise ValueError(f"key {key!r} names no server")
        return parts[parts.index("servers") + 1]
