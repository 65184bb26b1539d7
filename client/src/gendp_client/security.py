"""zenoh TLS (mutual authentication) and access control for networks beyond loopback.

Two pieces of native zenoh configuration, as ``{"dotted/path": value}`` settings that
:meth:`gendp_client.session.SessionConfig.to_zenoh` applies (or that go into a zenohd router's
JSON5 file, see ``docs/security.md``):

* :func:`tls_settings`: ``tls/`` endpoints with this side's certificate, the lab CA and
  ``enable_mtls`` so that a peer without a certificate signed by the lab CA is refused
  during the handshake.
* :class:`AclSpec`: the ``access_control`` block for the *protected side* (the GPU box's
  session, or the router in front of it). zenoh matches a TLS peer to a subject by the
  common name of its certificate (``robot-<id>`` / ``server-<id>``, see ``gendp-certs``).
  Default deny; a robot bridge may only

  - publish its own observations ``{prefix}/robots/<id>/obs``,
  - query its own ``{prefix}/robots/<id>/infer`` and any server's ``{prefix}/servers/*/info``,
  - declare its own liveliness token ``{prefix}/alive/robots/<id>`` and watch the servers'
    tokens ``{prefix}/alive/servers/*``,
  - subscribe to and receive only its own ``actions`` and ``errors``;

  servers may do everything under ``{prefix}/**`` (they are the only ones that may publish
  actions and errors). Everything else, from anyone, is denied.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from gendp_protocols import Keys
from pydantic import BaseModel, ConfigDict, Field, field_validator

ROBOT_CN_PREFIX = "robot-"
SERVER_CN_PREFIX = "server-"

ALL_MESSAGES = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
)


def robot_common_name(robot_id: str) -> str:
    """The certificate common name of a robot bridge: ``robot-<id>``."""
    Keys().obs(robot_id)  # same id rules as the key expressions
    return ROBOT_CN_PREFIX + robot_id


def server_common_name(server_id: str) -> str:
    """The certificate common name of a policy server: ``server-<id>``."""
    Keys().server_info(server_id)
    return SERVER_CN_PREFIX + server_id


def tls_settings(
    root_ca: Path | str,
    certificate: Path | str | None = None,
    private_key: Path | str | None = None,
    mutual: bool = True,
) -> dict[str, Any]:
    """zenoh ``transport/link/tls/*`` settings for one side.

    ``root_ca`` (the lab CA) verifies the other side; ``certificate``/``private_key`` are this
    side's identity, used both when listening and when connecting. ``mutual=True`` requires
    a valid client certificate from whoever connects to our ``tls/`` listeners.
    """
    if (certificate is None) != (private_key is None):
        raise ValueError("tls: give both certificate and private_key, or neither")
    files = {"root_ca_certificate": root_ca}
    if certificate is not None:
        files |= {
            "listen_certificate": certificate,
            "listen_private_key": private_key,
            "connect_certificate": certificate,
            "connect_private_key": private_key,
        }
    out: dict[str, Any] = {}
    for leaf, p in files.items():
        if not Path(p).is_file():
            raise ValueError(f"tls ({leaf}): {p} is not a file")
        out[f"transport/link/tls/{leaf}"] = str(p)
    if mutual:
        if certificate is None:
            raise ValueError("tls: mutual authentication needs this side's certificate and key")
        out["transport/link/tls/enable_mtls"] = True
    return out


class AclSpec(BaseModel):
    """Which robots and servers exist; :meth:`to_zenoh` builds the ``access_control`` block.

    Ids are the robot / server ids of the key expressions (``aloha-1``), not common names.
    ``extra_rules``/``extra_subjects``/``extra_policies`` are native zenoh entries appended
    as they are (e.g. a read-only viewer), for what this spec does not cover.
    """

    model_config = ConfigDict(extra="forbid")

    robots: list[str] = Field(default_factory=list)
    servers: list[str] = Field(default_factory=list)
    prefix: str = "gendp"
    default_permission: Literal["deny", "allow"] = "deny"
    extra_rules: list[dict[str, Any]] = Field(default_factory=list)
    extra_subjects: list[dict[str, Any]] = Field(default_factory=list)
    extra_policies: list[dict[str, Any]] = Field(default_factory=list)

    @field_validator("robots", "servers")
    @classmethod
    def _ids(cls, v: list[str]) -> list[str]:
        keys = Keys()
        for i in v:
            keys.obs(i)  # raises ValueError naming the bad id
        if len(set(v)) != len(v):
            raise ValueError(f"duplicate ids in {v}")
        return v

    @field_validator("prefix")
    @classmethod
    def _prefix(cls, v: str) -> str:
        Keys(v)
        return v

    def robot_rules(self, robot_id: str) -> list[dict[str, Any]]:
        """The allow rules for one robot bridge (subject ``robot-<id>``)."""
        k = Keys(self.prefix)
        rid = f"robot {robot_id}"
        return [
            _rule(f"{rid}: publish own obs", "ingress", ["put"], [k.obs(robot_id)]),
            _rule(
                f"{rid}: query own infer and server info",
                "ingress",
                ["query"],
                [k.infer(robot_id), k.all_server_info()],
            ),
            _rule(
                f"{rid}: replies to its queries",
                "egress",
                ["reply"],
                [k.infer(robot_id), k.all_server_info()],
            ),
            _rule(
                f"{rid}: subscribe own actions and errors",
                "ingress",
                ["declare_subscriber"],
                [k.actions(robot_id), k.errors(robot_id)],
            ),
            _rule(
                f"{rid}: receive own actions and errors",
                "egress",
                ["put"],
                [k.actions(robot_id), k.errors(robot_id)],
            ),
            _rule(
                f"{rid}: own liveliness token",
                "ingress",
                ["liveliness_token"],
                [k.alive_robot(robot_id)],
            ),
            _rule(
                f"{rid}: watch server tokens",
                "ingress",
                ["declare_liveliness_subscriber", "liveliness_query"],
                [k.all_alive_servers()],
            ),
            _rule(
                f"{rid}: see server tokens",
                "egress",
                ["liveliness_token"],
                [k.all_alive_servers()],
            ),
            # The servers' own declarations (what they subscribe to / answer) reach the robot
            # so that its session routes obs and queries to them; they carry no data.
            _rule(
                f"{rid}: learn server declarations",
                "egress",
                ["declare_subscriber", "declare_queryable", "declare_liveliness_subscriber"],
                [f"{self.prefix}/**"],
            ),
        ]

    def to_zenoh(self) -> dict[str, Any]:
        """The native ``access_control`` block (a JSON-able dict)."""
        rules: list[dict[str, Any]] = []
        subjects: list[dict[str, Any]] = []
        policies: list[dict[str, Any]] = []
        if self.servers:
            rules.append(
                _rule(
                    "servers: everything",
                    ["ingress", "egress"],
                    ALL_MESSAGES,
                    [f"{self.prefix}/**"],
                )
            )
            subjects.append(
                {
                    "id": "servers",
                    "cert_common_names": [server_common_name(s) for s in self.servers],
                }
            )
            policies.append(
                {"id": "servers", "rules": ["servers: everything"], "subjects": ["servers"]}
            )
        for r in self.robots:
            own = self.robot_rules(r)
            rules.extend(own)
            subjects.append({"id": f"robot {r}", "cert_common_names": [robot_common_name(r)]})
            policies.append(
                {"id": f"robot {r}", "rules": [x["id"] for x in own], "subjects": [f"robot {r}"]}
            )
        rules.extend(self.extra_rules)
        subjects.extend(self.extra_subjects)
        policies.extend(self.extra_policies)
        return {
            "enabled": True,
            "default_permission": self.default_permission,
            "rules": rules,
            "subjects": subjects,
            "policies": policies,
        }

    def settings(self) -> dict[str, Any]:
        """``{"access_control": block}`` for :attr:`SessionConfig.zenoh_overrides`-style use."""
        return {"access_control": self.to_zenoh()}


def _rule(
    rule_id: str, flows: str | list[str], messages: Any, key_exprs: list[str]
) -> dict[str, Any]:
    return {
        "id": rule_id,
        "permission": "allow",
        "flows": [flows] if isinstance(flows, str) else list(flows),
        "messages": list(messages),
        "key_exprs": list(key_exprs),
    }
