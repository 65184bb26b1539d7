"""zenoh session configuration: from code, a YAML/JSON5 file or ``GENDP_ZENOH_*`` env vars.

The default is a peer on loopback with scouting off that connects to
``tcp/127.0.0.1:7447``; the server side uses ``loopback(7447, listen=True)``.
Across hosts set ``connect`` (and/or ``listen``) to real endpoints, or ``mode="client"``
with a zenoh router.

Environment variables (each overrides the file named by ``GENDP_ZENOH_CONFIG``):

=============================  ===================================================
``GENDP_ZENOH_CONFIG``         path of a YAML (``.yaml``/``.yml``) or JSON5 file of
                               :class:`SessionConfig` fields
``GENDP_ZENOH_MODE``           ``peer`` or ``client``
``GENDP_ZENOH_CONNECT``        comma-separated endpoints, e.g. ``tcp/10.0.0.2:7447``
``GENDP_ZENOH_LISTEN``         comma-separated endpoints
``GENDP_ZENOH_MULTICAST``      ``1``/``0``: multicast scouting
``GENDP_ZENOH_GOSSIP``         ``1``/``0``: gossip scouting
``GENDP_ZENOH_SHM``            ``1``/``0``: shared memory between processes on one host
``GENDP_ZENOH_SHM_POOL_MB``    shared-memory pool size in MiB
``GENDP_ZENOH_TLS_ROOT_CA``    root CA certificate (PEM) for ``tls/`` endpoints
``GENDP_ZENOH_TLS_CERT``       this side's certificate (PEM)
``GENDP_ZENOH_TLS_KEY``        this side's private key (PEM)
``GENDP_ZENOH_TLS_MUTUAL``     ``1``/``0``: require the peer's certificate (default 1)
``GENDP_ZENOH_ACL``            YAML/JSON5 file of a :class:`~gendp_client.security.AclSpec`
``GENDP_ZENOH_NATIVE_CONFIG``  a native zenoh JSON5 config file used as the base
=============================  ===================================================
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import json5
import yaml
import zenoh
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from gendp_client.security import AclSpec

DEFAULT_PORT = 7447
DEFAULT_SHM_POOL_MB = 64
"""Room for several 6.1 MB 4-camera 640x480 RGBD frames in flight (zenoh's default is 16 MiB)."""

ENV_PREFIX = "GENDP_ZENOH_"
_ENDPOINT = re.compile(r"^[a-z][a-z0-9-]*/\S+$")
_TRUE = {"1", "true", "yes", "on"}
_FALSE = {"0", "false", "no", "off"}


class SessionConfigError(ValueError):
    """A session setting that cannot be used; ``setting`` names it."""

    def __init__(self, setting: str, message: str) -> None:
        self.setting = setting
        super().__init__(f"{setting}: {message}")


class SessionConfig(BaseModel):
    """Everything needed to open a zenoh session.

    ``zenoh_overrides`` holds extra native settings as ``{"dotted/path": value}``, applied last,
    e.g. ``{"transport/link/tx/lease": 5000}``.
    """

    model_config = ConfigDict(extra="forbid")

    mode: Literal["peer", "client"] = "peer"
    listen: list[str] = Field(default_factory=list)
    connect: list[str] = Field(default_factory=lambda: [f"tcp/127.0.0.1:{DEFAULT_PORT}"])
    multicast_scouting: bool = False
    gossip_scouting: bool = False
    shared_memory: bool = True
    shm_pool_mb: int = Field(DEFAULT_SHM_POOL_MB, ge=1, le=16384)
    tls_root_ca: Path | None = None
    tls_certificate: Path | None = None
    tls_private_key: Path | None = None
    tls_mutual: bool = True
    """With a root CA, certificate and key all set: refuse peers without a valid certificate."""
    access_control: AclSpec | None = None
    """zenoh access control for the protected side (GPU box or router); see security.py."""
    native_config: Path | None = None
    zenoh_overrides: dict[str, Any] = Field(default_factory=dict)

    @field_validator("listen", "connect")
    @classmethod
    def _endpoints(cls, v: list[str]) -> list[str]:
        for e in v:
            if not _ENDPOINT.match(e):
                raise ValueError(
                    f"endpoint {e!r} is not 'PROTOCOL/ADDRESS' (e.g. tcp/127.0.0.1:7447)"
                )
        return v

    # ------------------------------------------------------------------ sources
    @classmethod
    def from_file(cls, path: str | Path) -> SessionConfig:
        """Read a YAML (``.yaml``/``.yml``) or JSON5/JSON (``.json5``/``.json``) file."""
        path = Path(path)
        return cls._validated(_read_mapping(path), source=str(path))

    @classmethod
    def from_env(
        cls, env: Mapping[str, str] | None = None, base: SessionConfig | None = None
    ) -> SessionConfig:
        """``base`` (or the file in ``GENDP_ZENOH_CONFIG``, or the defaults) overridden by
        the ``GENDP_ZENOH_*`` variables of ``env`` (default ``os.environ``)."""
        env = os.environ if env is None else env
        if base is None:
            file = env.get(ENV_PREFIX + "CONFIG")
            base = cls.from_file(file) if file else cls()
        data = base.model_dump(exclude_unset=False)
        for suffix, setting, parse in _ENV_SETTINGS:
            name = ENV_PREFIX + suffix
            if name in env:
                try:
                    data[setting] = parse(env[name])
                except ValueError as e:
                    raise SessionConfigError(name, str(e)) from None
        return cls._validated(data, source="environment")

    @classmethod
    def _validated(cls, data: dict[str, Any], source: str) -> SessionConfig:
        try:
            return cls.model_validate(data)
        except ValidationError as e:
            first = e.errors()[0]
            setting = ".".join(str(p) for p in first["loc"]) or "config"
            raise SessionConfigError(f"{source}: {setting}", first["msg"]) from None

    # ------------------------------------------------------------------ zenoh
    def to_zenoh(self) -> zenoh.Config:
        """The native zenoh configuration."""
        if self.native_config is not None:
            if not self.native_config.is_file():
                raise SessionConfigError("native_config", f"{self.native_config} is not a file")
            conf = zenoh.Config.from_file(str(self.native_config))
        else:
            conf = zenoh.Config()
        settings: dict[str, Any] = {
            "mode": self.mode,
            "scouting/multicast/enabled": self.multicast_scouting,
            "scouting/gossip/enabled": self.gossip_scouting,
            "transport/shared_memory/enabled": self.shared_memory,
            "transport/shared_memory/transport_optimization/pool_size": self.shm_pool_mb << 20,
        }
        if self.listen:
            settings["listen/endpoints"] = self.listen
        if self.connect:
            settings["connect/endpoints"] = self.connect
        tls = {
            "root_ca_certificate": self.tls_root_ca,
            "listen_certificate": self.tls_certificate,
            "listen_private_key": self.tls_private_key,
        }
        for leaf, p in tls.items():
            if p is not None:
                if not Path(p).is_file():
                    raise SessionConfigError(f"tls ({leaf})", f"{p} is not a file")
                settings[f"transport/link/tls/{leaf}"] = str(p)
        if self.tls_certificate is not None and self.tls_private_key is not None:
            # the same pair authenticates this side when it connects (mutual TLS).
            settings["transport/link/tls/connect_certificate"] = str(self.tls_certificate)
            settings["transport/link/tls/connect_private_key"] = str(self.tls_private_key)
            if self.tls_root_ca is not None and self.tls_mutual:
                settings["transport/link/tls/enable_mtls"] = True
        if self.access_control is not None:
            settings["access_control"] = self.access_control.to_zenoh()
        settings.update(self.zenoh_overrides)
        for key, value in settings.items():
            try:
                conf.insert_json5(key, json.dumps(value))
            except Exception as e:
                raise SessionConfigError(key, f"zenoh refuses {value!r}: {e}") from None
        return conf


def _parse_endpoints(v: str) -> list[str]:
    return [e.strip() for e in v.split(",") if e.strip()]


def _parse_bool(v: str) -> bool:
    s = v.strip().lower()
    if s in _TRUE:
        return True
    if s in _FALSE:
        return False
    raise ValueError(f"{v!r} is not a boolean (use 1/0, true/false, yes/no, on/off)")


def _parse_int(v: str) -> int:
    try:
        return int(v.strip())
    except ValueError:
        raise ValueError(f"{v!r} is not an integer") from None


_ENV_SETTINGS: list[tuple[str, str, Any]] = [
    ("MODE", "mode", str.strip),
    ("CONNECT", "connect", _parse_endpoints),
    ("LISTEN", "listen", _parse_endpoints),
    ("MULTICAST", "multicast_scouting", _parse_bool),
    ("GOSSIP", "gossip_scouting", _parse_bool),
    ("SHM", "shared_memory", _parse_bool),
    ("SHM_POOL_MB", "shm_pool_mb", _parse_int),
    ("TLS_ROOT_CA", "tls_root_ca", str.strip),
    ("TLS_CERT", "tls_certificate", str.strip),
    ("TLS_KEY", "tls_private_key", str.strip),
    ("TLS_MUTUAL", "tls_mutual", _parse_bool),
    ("ACL", "access_control", lambda v: _read_mapping(Path(v.strip()))),
    ("NATIVE_CONFIG", "native_config", str.strip),
]


def _read_mapping(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise SessionConfigError(str(path), "config file does not exist")
    text = path.read_text()
    suffix = path.suffix.lower()
    try:
        if suffix in (".yaml", ".yml"):
            data = yaml.safe_load(text)
        elif suffix in (".json5", ".json"):
            data = json5.loads(text)
        else:
            raise SessionConfigError(str(path), "use a .yaml, .yml, .json5 or .json file")
    except SessionConfigError:
        raise
    except Exception as e:
        raise SessionConfigError(str(path), f"cannot parse: {e}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise SessionConfigError(str(path), f"expected a mapping, got {type(data).__name__}")
    return data


def loopback(port: int = DEFAULT_PORT, listen: bool = False) -> SessionConfig:
    """A peer on ``tcp/127.0.0.1:PORT`` with multicast and gossip scouting off.

    ``listen=True`` for the side that others connect to (the server, or a test's fake
    server); ``listen=False`` connects to it.
    """
    endpoint = f"tcp/127.0.0.1:{port}"
    return SessionConfig(
        mode="peer",
        listen=[endpoint] if listen else [],
        connect=[] if listen else [endpoint],
        multicast_scouting=False,
        gossip_scouting=False,
    )


def open_session(cfg: SessionConfig | None = None) -> zenoh.Session:
    """Open a zenoh session (``cfg`` defaults to :meth:`SessionConfig.from_env`).

    Close it with ``session.close()`` or use it as a context manager.
    """
    cfg = SessionConfig.from_env() if cfg is None else cfg
    return zenoh.open(cfg.to_zenoh())
