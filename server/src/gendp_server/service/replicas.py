"""Server replicas: which ``gendp-server`` process serves which robot.

Several servers on one zenoh network share the robots. Each replica declares the liveliness
token ``{prefix}/alive/servers/{id}`` (see :mod:`gendp_server.service.server`) and watches
everyone's with a liveliness subscriber (``history=True``, so the replicas already up are
seen at once). The owner of a robot is a pure function of the live set:

1. the server named for it in ``replicas.assignment`` when that server is live, else
2. rendezvous (highest-random-weight) hashing of ``(server_id, robot_id)`` over the live
   replicas: every replica computes the same owner from the same live set, and when a replica
   leaves only its own robots move (each to the replica with its next-highest weight).

A replica ignores the observations and ``infer`` queries of robots it does not own (counted
in :meth:`ServiceMetrics.counters` as ``replica_ignored_obs`` / ``replica_ignored_infer``),
checks ownership again when the worker takes a job (``replica_dropped_jobs``) and right before
it publishes a chunk (``replica_withheld_chunks``). When a replica dies, zenoh withdraws its
token (at once when its TCP links close, after the lease when the host goes silent) and the
survivors take its robots from the next observation on.

The ownership rule applies to robots that speak zenoh; gRPC clients pick their server
themselves and are never filtered here.
"""

from __future__ import annotations

import hashlib
import logging
import threading
from collections.abc import Iterable
from typing import Literal

import zenoh
from gendp_client.session import SessionConfig
from gendp_protocols.keys import Keys
from gendp_server.service.logs import log_event
from gendp_server.service.metrics import ServiceMetrics
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

log = logging.getLogger("gendp_server.service.replicas")

LEASE_KEY = "transport/link/tx/lease"
KEEP_ALIVE_KEY = "transport/link/tx/keep_alive"


class ReplicaSettings(BaseModel):
    """``replicas:`` in the server settings.

    ``enabled`` turns on ownership (off: this server answers every robot, as a lone server
    does). A non-empty ``assignment`` implies ``enabled``.
    """

    model_config = ConfigDict(extra="forbid")

    enabled: bool = False
    assignment: dict[str, str] = Field(default_factory=dict)
    """``{robot_id: server_id}``; a robot whose server is not live falls back to rendezvous
    hashing over the live replicas; robots not listed always use rendezvous hashing."""
    lease_ms: int | None = Field(default=1000, ge=100)
    """zenoh link lease of this server: peers declare it gone (and drop its token) after this
    long without hearing from it, the bound for a frozen process or a pulled cable (a killed
    process closes its TCP links, which is noticed at once). None keeps zenoh's 10 s."""
    keep_alive: int = Field(default=4, ge=1)
    """Keep-alive messages per lease (zenoh's ``transport/link/tx/keep_alive``)."""

    @field_validator("assignment")
    @classmethod
    def _ids(cls, v: dict[str, str]) -> dict[str, str]:
        keys = Keys()
        for robot_id, server_id in v.items():
            try:
                keys.obs(robot_id)
                keys.alive_server(server_id)
            except ValueError as e:
                raise ValueError(f"replicas.assignment[{robot_id!r}]: {e}") from None
        return v

    @model_validator(mode="after")
    def _assignment_enables(self) -> ReplicaSettings:
        if self.assignment and not self.enabled:
            self.enabled = True
        return self

    def session_config(self, base: SessionConfig) -> SessionConfig:
        """``base`` with this lease and keep-alive (explicit ``zenoh_overrides`` win)."""
        if self.lease_ms is None:
            return base
        overrides = {LEASE_KEY: self.lease_ms, KEEP_ALIVE_KEY: self.keep_alive}
        overrides.update(base.zenoh_overrides)
        return base.model_copy(update={"zenoh_overrides": overrides})


def rendezvous_weight(server_id: str, robot_id: str) -> int:
    """The highest-random-weight score of ``server_id`` for ``robot_id`` (64-bit, stable
    across processes and Python versions)."""
    digest = hashlib.blake2b(f"{server_id}\x00{robot_id}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "big")


def owner_of(robot_id: str, live: Iterable[str], assignment: dict[str, str]) -> str | None:
    """The replica that serves ``robot_id`` among the ``live`` ones (None when none is)."""
    live = set(live)
    assigned = assignment.get(robot_id)
    if assigned is not None and assigned in live:
        return assigned
    if not live:
        return None
    return max(live, key=lambda s: (rendezvous_weight(s, robot_id), s))


class ReplicaSet:
    """This server's view of the live replicas and the robots it owns.

    Declare it before the server's observation subscriber (so the live set is known before
    the first frame) and :meth:`close` it after the worker stopped. Thread-safe: zenoh's
    callback threads and the inference worker call :meth:`owns` concurrently.
    """

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        server_id: str,
        settings: ReplicaSettings,
        metrics: ServiceMetrics,
    ) -> None:
        self.keys = keys
        self.server_id = server_id
        self.settings = settings
        self.metrics = metrics
        self._lock = threading.Lock()
        self._live: set[str] = {server_id}
        self._seen_robots: set[str] = set()
        self._owned_cache: dict[str, bool] = {}
        self._sub = session.liveliness().declare_subscriber(
            keys.all_alive_servers(), self._on_liveliness, history=True
        )
        log_event(
            log,
            "replicas",
            server_id=server_id,
            assignment=settings.assignment,
            lease_ms=settings.lease_ms,
            live=sorted(self.live()),
        )

    # ------------------------------------------------------------------ membership
    def live(self) -> set[str]:
        """Ids of the replicas whose token is present (this one always included)."""
        with self._lock:
            return set(self._live)

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        try:
            sid = self.keys.server_id_of(str(sample.key_expr))
        except ValueError:
            return
        if sid == self.server_id:
            return  # this server is live for itself while it serves
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._lock:
            before = {r: self._owns_locked(r) for r in self._seen_robots}
            if alive:
                if sid in self._live:
                    return
                self._live.add(sid)
            else:
                if sid not in self._live:
                    return
                self._live.discard(sid)
            self._owned_cache.clear()
            after = {r: self._owns_locked(r) for r in self._seen_robots}
            live = sorted(self._live)
        gained = sorted(r for r, owned in after.items() if owned and not before[r])
        lost = sorted(r for r, owned in after.items() if not owned and before[r])
        self.metrics.count("replica_membership_changes")
        log_event(
            log,
            "replica_up" if alive else "replica_down",
            replica=sid,
            live=live,
            robots_gained=gained,
            robots_lost=lost,
        )

    # ------------------------------------------------------------------ ownership
    def owner(self, robot_id: str) -> str | None:
        with self._lock:
            return owner_of(robot_id, self._live, self.settings.assignment)

    def _owns_locked(self, robot_id: str) -> bool:
        owned = self._owned_cache.get(robot_id)
        if owned is None:
            owned = owner_of(robot_id, self._live, self.settings.assignment) == self.server_id
            self._owned_cache[robot_id] = owned
        return owned

    def owns(self, robot_id: str) -> bool:
        """True when this replica serves ``robot_id`` now."""
        with self._lock:
            return self._owns_locked(robot_id)

    def accept(self, robot_id: str, what: str) -> bool:
        """Record that ``robot_id`` talks zenoh; True when this replica should serve it.
        ``what`` (``obs`` or ``infer``) names the counter of ignored messages."""
        with self._lock:
            self._seen_robots.add(robot_id)
            owned = self._owns_locked(robot_id)
        if not owned:
            self.metrics.count(f"replica_ignored_{what}")
        return owned

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:
            log.debug("undeclare failed", exc_info=True)

    # ------------------------------------------------------------------ worker side
    def serves(
        self, robot_id: str, transport: str, stage: Literal["take", "chunk", "error"], seq: int
    ) -> bool:
        """The worker's filter: False for a zenoh robot this replica no longer owns (a frame
        queued just before the robot moved). Dropped jobs (``take``) and withheld chunks
        are counted; an unanswered zenoh query is finalized when its job is dropped."""
        if transport != "zenoh" or self.owns(robot_id):
            return True
        if stage == "take":
            self.metrics.count("replica_dropped_jobs")
        elif stage == "chunk":
            self.metrics.count("replica_withheld_chunks")
            log_event(
                log,
                "chunk_withheld",
                logging.INFO,
                robot_id=robot_id,
                seq=seq,
                owner=self.owner(robot_id),
            )
        return False
