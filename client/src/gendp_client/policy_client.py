"""PolicyClient: the bridge's side of the wire protocol.

It discovers policy servers by their liveliness tokens, handshakes with one (queries
its ServerInfo and checks the protocol version and action space), publishes
observations, answers ``infer`` calls, and delivers ActionChunks and Errors to the
caller. When the server's token disappears the client reports it; when a token
reappears it handshakes again, so a restarted server is picked up without the
bridge doing anything.

Threading: zenoh calls the subscriber callbacks on its own threads. Those callbacks
only decode, record and hand the message to the user's callback; nothing is raised
into zenoh (a malformed message is counted and reported through ``on_error``).
Handshakes after a liveliness change run on a short-lived worker thread, because a
query must not be issued from inside a zenoh callback. Every public method may be
called from any thread.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter, OrderedDict
from collections.abc import Callable, Iterable

import zenoh
from gendp_protocols import (
    ACTION_SPACES,
    DEFAULT_MAX_BYTES,
    PROTOCOL_VERSION,
    RAW,
    ActionChunk,
    Compression,
    Error,
    Keys,
    Observation,
    ProtocolError,
    ServerInfo,
    decode,
    encode,
)
from gendp_protocols.messages import PROTOCOL_MAJOR

from gendp_client.scheduling import ActionScheduler, DelayEstimator, prefixed_observation

log = logging.getLogger(__name__)

INCOMPATIBLE_SERVER = "incompatible_server"
"""Error.code of the locally made Error passed to ``on_error`` when a re-handshake fails."""

ChunkCallback = Callable[[ActionChunk], None]
ErrorCallback = Callable[[Error], None]
ServerCallback = Callable[[str, bool], None]
ServerSwitchCallback = Callable[[str, str], None]

SEEN_CHUNKS_KEPT = 4096
"""How many recent (episode_id, obs_seq) keys the duplicate-chunk filter remembers."""


class IncompatibleServer(RuntimeError):
    """The server speaks another protocol major version or produces an action space this
    client does not accept. ``field`` names the ServerInfo field that does not fit."""

    def __init__(self, server_id: str, field: str, message: str) -> None:
        self.server_id = server_id
        self.field = field
        super().__init__(f"server {server_id!r}: {field}: {message}")


class ServerError(RuntimeError):
    """The server answered with an :class:`Error` (kept as ``.error``)."""

    def __init__(self, error: Error) -> None:
        self.error = error
        where = f" (field {error.field})" if error.field else ""
        super().__init__(f"{error.code}{where}: {error.message}")


class NoServer(TimeoutError):
    """No compatible server answered within the timeout."""


def check_compatible(info: ServerInfo, accept_action_spaces: Iterable[str] | None) -> None:
    """Raise :class:`IncompatibleServer` unless this client can use the server."""
    try:
        major = int(info.protocol_version.split(".", 1)[0])
    except ValueError:
        raise IncompatibleServer(
            info.server_id, "protocol_version", f"{info.protocol_version!r} is not 'MAJOR.MINOR'"
        ) from None
    if major != PROTOCOL_MAJOR:
        raise IncompatibleServer(
            info.server_id,
            "protocol_version",
            f"server speaks {info.protocol_version}, this client speaks {PROTOCOL_VERSION}",
        )
    if info.action_space not in ACTION_SPACES:
        raise IncompatibleServer(
            info.server_id, "action_space", f"unknown action space {info.action_space!r}"
        )
    accepted = None if accept_action_spaces is None else set(accept_action_spaces)
    if accepted is not None and info.action_space not in accepted:
        raise IncompatibleServer(
            info.server_id,
            "action_space",
            f"server produces {info.action_space!r}, this client accepts {sorted(accepted)}",
        )
    per_arm = ACTION_SPACES[info.action_space]
    if info.action_dim <= 0 or info.action_dim % per_arm:
        raise IncompatibleServer(
            info.server_id,
            "action_dim",
            f"{info.action_dim} is not a positive multiple of {per_arm} ({info.action_space})",
        )


def check_robot_of(obs: Observation, robot_id: str) -> None:
    """Raise ``ValueError`` unless ``obs`` is for ``robot_id`` (the client's own robot)."""
    if obs.robot_id != robot_id:
        raise ValueError(
            f"robot_id: observation is for {obs.robot_id!r}, this client is {robot_id!r}"
        )


class PolicyClient:
    """Connects one robot to a policy server.

    Args:
        session: an open zenoh session (see :func:`gendp_client.session.open_session`).
        robot_id: this robot's id, used in every key.
        keys: key expressions (change the prefix to run several systems side by side).
        accept_action_spaces: action-space names this robot can execute; None accepts any.
        max_bytes: largest message accepted from the server.
        server_id: talk only to this server; None takes the first compatible one.
        compression: how observations are encoded (RAW on one host).
        on_chunk, on_error, on_server: callbacks (also settable as attributes later).
            They run on zenoh's threads: keep them short.
        on_server_switch: ``(old_server_id, new_server_id)`` when a chunk arrives from another
            server than the previous chunk (a replica took this robot over); also counted
            as ``counters["server_switches"]``.

    Only the first streamed chunk per ``(episode_id, obs_seq)`` is delivered (replicas that
    briefly disagree on the owner could both answer); later ones are counted as
    ``counters["duplicate_chunks"]`` and dropped.
    """

    def __init__(
        self,
        session: zenoh.Session,
        robot_id: str,
        keys: Keys = Keys(),
        accept_action_spaces: Iterable[str] | None = None,
        max_bytes: int = DEFAULT_MAX_BYTES,
        server_id: str | None = None,
        compression: Compression = RAW,
        on_chunk: ChunkCallback | None = None,
        on_error: ErrorCallback | None = None,
        on_server: ServerCallback | None = None,
        on_server_switch: ServerSwitchCallback | None = None,
    ) -> None:
        self.session = session
        self.robot_id = robot_id
        self.keys = keys
        self.accept_action_spaces = (
            None if accept_action_spaces is None else frozenset(accept_action_spaces)
        )
        for space in self.accept_action_spaces or ():
            if space not in ACTION_SPACES:
                raise ValueError(
                    f"accept_action_spaces: unknown action space {space!r} "
                    f"(known: {', '.join(ACTION_SPACES)})"
                )
        self.max_bytes = max_bytes
        self.preferred_server_id = server_id
        self.compression = compression
        self.on_chunk = on_chunk
        self.on_error = on_error
        self.on_server = on_server
        self.on_server_switch = on_server_switch
        self.counters: Counter[str] = Counter()
        self.delay = DelayEstimator()
        self.now_ns: Callable[[], int] = time.time_ns
        """The clock chunk arrivals are stamped on for :attr:`delay` (the capture clock; a
        simulated robot on simulated time sets its own)."""
        """Round trips (capture -> chunk in hand) of this robot's chunks; its p90 is the delay
        :meth:`with_prefix` commits to."""
        self._seen_chunks: OrderedDict[tuple[str, int], str] = OrderedDict()
        self._chunk_server: str | None = None

        self._lock = threading.RLock()
        self._changed = threading.Condition(self._lock)
        self._alive_servers: set[str] = set()
        self._info: ServerInfo | None = None
        self._latest: ActionChunk | None = None
        self._last_incompatible: IncompatibleServer | None = None
        self._handshaking: set[str] = set()
        self._threads: list[threading.Thread] = []
        self._closed = False

        self._obs_pub = session.declare_publisher(
            keys.obs(robot_id),
            congestion_control=zenoh.CongestionControl.BLOCK,  # DROP can lose fragments
            express=True,
        )
        self._actions_sub = session.declare_subscriber(keys.actions(robot_id), self._on_actions)
        self._errors_sub = session.declare_subscriber(keys.errors(robot_id), self._on_errors)
        self._token = session.liveliness().declare_token(keys.alive_robot(robot_id))
        self._alive_sub = session.liveliness().declare_subscriber(
            keys.all_alive_servers(), self._on_liveliness, history=True
        )

    # ------------------------------------------------------------------ state
    def _count(self, name: str) -> None:
        with self._lock:
            self.counters[name] += 1

    @property
    def info(self) -> ServerInfo | None:
        """The ServerInfo of the current server from the last handshake, or None."""
        with self._lock:
            return self._info

    @property
    def server_id(self) -> str | None:
        with self._lock:
            return None if self._info is None else self._info.server_id

    @property
    def server_alive(self) -> bool:
        """True while the handshaken server's liveliness token is present."""
        with self._lock:
            return self._info is not None and self._info.server_id in self._alive_servers

    def alive_servers(self) -> set[str]:
        """Ids of every server whose liveliness token is present now."""
        with self._lock:
            return set(self._alive_servers)

    @property
    def current_chunk_server(self) -> str | None:
        """``server_id`` of the last chunk received (the replica serving this robot now)."""
        with self._lock:
            return self._chunk_server

    def latest_chunk(self) -> ActionChunk | None:
        """The received chunk that answers the newest observation (by capture time)."""
        with self._lock:
            return self._latest

    # ------------------------------------------------------------------ handshake
    def connect(self, timeout_s: float = 10.0) -> ServerInfo:
        """Wait for a server and handshake with it.

        Tries every server whose token is present. Raises :class:`IncompatibleServer` as
        soon as every present server has refused (protocol version, action space), or
        :class:`NoServer` if none answered within ``timeout_s``.
        """
        deadline = time.monotonic() + timeout_s
        tried: set[str] = set()
        while True:
            with self._lock:
                if self._info is not None and self._info.server_id in self._alive_servers:
                    return self._info
                candidates = sorted(self._candidates() - tried)
            refused: IncompatibleServer | None = None
            for sid in candidates:
                tried.add(sid)
                try:
                    # bounded per server, so one unresponsive server does not use up the timeout
                    per_server_s = min(2.0, max(0.1, deadline - time.monotonic()))
                    return self.handshake(sid, timeout_s=per_server_s)
                except IncompatibleServer as e:
                    refused = e
                except TimeoutError:
                    tried.discard(sid)  # token seen but no info reply yet: try again
            if refused is not None:
                with self._lock:
                    every_alive_refused = self._candidates() <= tried
                if every_alive_refused:
                    raise refused
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                with self._lock:
                    if self._last_incompatible is not None:
                        raise self._last_incompatible
                want = self.preferred_server_id or "any server"
                raise NoServer(
                    f"no compatible server ({want}) answered on "
                    f"{self.keys.all_alive_servers()} within {timeout_s:.1f} s"
                )
            with self._changed:
                self._changed.wait(min(remaining, 0.2))

    def handshake(self, server_id: str, timeout_s: float = 2.0) -> ServerInfo:
        """Query ``server_id``'s info, check it and make it the current server."""
        try:
            info = self._query_info(server_id, timeout_s)
            check_compatible(info, self.accept_action_spaces)
        except IncompatibleServer as e:
            with self._lock:
                self._last_incompatible = e
            self._count("incompatible_server")
            raise
        with self._changed:
            self._info = info
            self._last_incompatible = None
            self._changed.notify_all()
        self._count("handshakes")
        log.info("handshake with server %s (%s, %s)", server_id, info.policy_name, info.state)
        return info

    def refresh_info(self, timeout_s: float = 2.0) -> ServerInfo:
        """Query the current server's info again (e.g. to see it become ``ready``)."""
        sid = self.server_id
        if sid is None:
            raise NoServer("refresh_info: no server handshaken yet; call connect() first")
        return self.handshake(sid, timeout_s)

    def wait_ready(self, timeout_s: float = 60.0, poll_s: float = 0.5) -> ServerInfo:
        """Connect if needed, then poll the server's info until its state is ``ready``
        (a server reports ``starting``/``warming`` while it loads and warms up)."""
        deadline = time.monotonic() + timeout_s
        info = self.connect(timeout_s)
        while info.state != "ready":
            if time.monotonic() + poll_s > deadline:
                raise NoServer(
                    f"server {info.server_id!r} is still {info.state!r} after {timeout_s:.1f} s"
                )
            time.sleep(poll_s)
            try:
                info = self.refresh_info(timeout_s=max(0.1, min(2.0, deadline - time.monotonic())))
            except TimeoutError:
                info = self.connect(max(0.1, deadline - time.monotonic()))
        return info

    def _query_info(self, server_id: str, timeout_s: float) -> ServerInfo:
        replies = self.session.get(self.keys.server_info(server_id), timeout=timeout_s)
        for reply in replies:
            if reply.ok is None:
                payload = reply.err.payload.to_bytes()
                err = self._decode_error_payload(payload)
                raise ServerError(err)
            try:
                info = decode(
                    reply.ok.payload.to_bytes(), expect=ServerInfo, max_bytes=self.max_bytes
                )
            except ProtocolError as e:
                if e.code == "version_mismatch":
                    raise IncompatibleServer(server_id, "protocol_version", e.detail) from None
                raise IncompatibleServer(server_id, e.field, e.detail) from None
            if info.server_id != server_id:
                raise IncompatibleServer(
                    server_id, "server_id", f"info says {info.server_id!r}, key says {server_id!r}"
                )
            return info
        raise TimeoutError(
            f"server {server_id!r} did not answer {self.keys.server_info(server_id)} "
            f"within {timeout_s:.1f} s"
        )

    def _candidates(self) -> set[str]:
        if self.preferred_server_id is not None:
            return self._alive_servers & {self.preferred_server_id}
        return set(self._alive_servers)

    # ------------------------------------------------------------------ sending
    def publish(self, obs: Observation, history_only: bool = False) -> None:
        """Send an observation on ``.../obs``; chunks arrive through ``on_chunk``.

        ``history_only``: mark it (``Observation.history_only``, protocol 1.1) so the server
        keeps it in the robot's history but answers it with no chunk; a 1.0 server still
        answers it."""
        check_robot_of(obs, self.robot_id)
        if history_only and not obs.history_only:
            obs = obs.model_copy(update={"history_only": True})
        self._obs_pub.put(encode(obs, self.compression))
        self._count("obs_published")

    def with_prefix(
        self,
        obs: Observation,
        scheduler: ActionScheduler,
        now_ns: int | None = None,
        time_scale: float = 1.0,
    ) -> Observation:
        """``obs`` carrying the committed prefix (protocol 1.2, real-time chunking): the
        actions ``scheduler`` will execute from ``obs``'s capture until :attr:`delay` (p90 of
        recent round trips) later, which it then commits to executing
        (:func:`~gendp_client.scheduling.prefixed_observation`; ``now_ns`` and
        ``time_scale`` for a scheduler on another clock). ``obs`` unchanged when nothing is
        scheduled; a server older than 1.2 ignores the prefix (its chunks are then
        unconditioned)."""
        return prefixed_observation(obs, scheduler, self.delay, now_ns, time_scale)

    def infer(self, obs: Observation, timeout_s: float = 2.0) -> ActionChunk:
        """Ask for one chunk synchronously through the ``.../infer`` queryable.

        Raises :class:`ServerError` if the server answers with an Error and TimeoutError
        if nobody answers within ``timeout_s``.
        """
        check_robot_of(obs, self.robot_id)
        replies = self.session.get(
            self.keys.infer(self.robot_id),
            payload=encode(obs, self.compression),
            timeout=timeout_s,
            congestion_control=zenoh.CongestionControl.BLOCK,
            express=True,
        )
        for reply in replies:
            if reply.ok is None:
                raise ServerError(self._decode_error_payload(reply.err.payload.to_bytes()))
            try:
                msg = decode(
                    reply.ok.payload.to_bytes(),
                    expect=(ActionChunk, Error),
                    max_bytes=self.max_bytes,
                )
            except ProtocolError as e:
                self._count("malformed_reply")
                raise ServerError(
                    Error(code=e.code, field=e.field, message=f"malformed reply: {e.detail}")
                ) from None
            if isinstance(msg, Error):
                raise ServerError(msg)
            self.delay.record_chunk(msg, self.now_ns())
            self._record_chunk(msg)
            self._note_chunk_server(msg)
            return msg
        self._count("infer_timeouts")
        raise TimeoutError(f"no reply on {self.keys.infer(self.robot_id)} within {timeout_s:.1f} s")

    def _decode_error_payload(self, payload: bytes) -> Error:
        try:
            return decode(payload, expect=Error, max_bytes=self.max_bytes)
        except ProtocolError as e:
            text = payload[:200].decode("utf-8", "replace")
            return Error(
                code="malformed", field=e.field, message=f"undecodable error reply: {text}"
            )

    # ------------------------------------------------------------------ zenoh callbacks
    def _on_actions(self, sample: zenoh.Sample) -> None:
        try:
            chunk = decode(sample.payload.to_bytes(), expect=ActionChunk, max_bytes=self.max_bytes)
        except ProtocolError as e:
            self._count("malformed_chunks")
            self._deliver_error(
                Error(
                    code=e.code,
                    field=e.field,
                    message=f"malformed chunk on {sample.key_expr}: {e.detail}",
                    robot_id=self.robot_id,
                )
            )
            return
        except Exception as e:  # never raise into zenoh's thread
            log.exception("decoding a chunk failed")
            self._count("malformed_chunks")
            self._deliver_error(Error(code="malformed", message=str(e), robot_id=self.robot_id))
            return
        if chunk.robot_id != self.robot_id:
            self._count("foreign_chunks")
            self._deliver_error(
                Error(
                    code="invalid_field",
                    field="robot_id",
                    message=f"chunk for {chunk.robot_id!r} arrived on {self.robot_id!r}'s key",
                    robot_id=self.robot_id,
                    seq=chunk.obs_seq,
                )
            )
            return
        if (
            self.accept_action_spaces is not None
            and chunk.action_space not in self.accept_action_spaces
        ):
            self._count("refused_chunks")
            self._deliver_error(
                Error(
                    code="invalid_field",
                    field="action_space",
                    message=f"chunk is {chunk.action_space!r}, this client accepts "
                    f"{sorted(self.accept_action_spaces)}",
                    robot_id=self.robot_id,
                    seq=chunk.obs_seq,
                )
            )
            return
        if not self._first_chunk(chunk):
            return
        self.delay.record_chunk(chunk, self.now_ns())
        self._record_chunk(chunk)
        self._note_chunk_server(chunk)
        cb = self.on_chunk
        if cb is not None:
            try:
                cb(chunk)
            except Exception:
                log.exception("on_chunk callback raised")

    def _first_chunk(self, chunk: ActionChunk) -> bool:
        """True for the first chunk of its (episode_id, obs_seq); counts the others."""
        key = (chunk.episode_id, chunk.obs_seq)
        with self._lock:
            if key in self._seen_chunks:
                self.counters["duplicate_chunks"] += 1
                first = self._seen_chunks[key]
                log.warning(
                    "duplicate chunk for %s seq %d from %s (first from %s) dropped",
                    chunk.episode_id, chunk.obs_seq, chunk.server_id, first,
                )  # fmt: skip
                return False
            self._seen_chunks[key] = chunk.server_id
            while len(self._seen_chunks) > SEEN_CHUNKS_KEPT:
                self._seen_chunks.popitem(last=False)
            return True

    def _note_chunk_server(self, chunk: ActionChunk) -> None:
        with self._lock:
            old, self._chunk_server = self._chunk_server, chunk.server_id
            switched = old is not None and old != chunk.server_id
            if switched:
                self.counters["server_switches"] += 1
        if switched:
            log.info("chunks now come from server %s (was %s)", chunk.server_id, old)
            cb = self.on_server_switch
            if cb is not None:
                try:
                    cb(old, chunk.server_id)  # type: ignore[arg-type]
                except Exception:
                    log.exception("on_server_switch callback raised")

    def _record_chunk(self, chunk: ActionChunk) -> None:
        with self._lock:
            self._count("chunks")
            if (
                self._latest is None
                or chunk.obs_capture_time_ns >= self._latest.obs_capture_time_ns
            ):
                self._latest = chunk

    def _on_errors(self, sample: zenoh.Sample) -> None:
        try:
            err = decode(sample.payload.to_bytes(), expect=Error, max_bytes=self.max_bytes)
        except ProtocolError as e:
            self._count("malformed_errors")
            err = Error(
                code=e.code,
                field=e.field,
                message=f"malformed error message on {sample.key_expr}: {e.detail}",
                robot_id=self.robot_id,
            )
        except Exception as e:
            log.exception("decoding an error failed")
            err = Error(code="malformed", message=str(e), robot_id=self.robot_id)
        self._count("errors")
        self._deliver_error(err)

    def _deliver_error(self, err: Error) -> None:
        cb = self.on_error
        if cb is None:
            log.warning("server error %s (%s): %s", err.code, err.field, err.message)
            return
        try:
            cb(err)
        except Exception:
            log.exception("on_error callback raised")

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        try:
            sid = self.keys.server_id_of(str(sample.key_expr))
        except ValueError:
            return
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._changed:
            if self._closed:
                return
            if alive:
                self._alive_servers.add(sid)
            else:
                self._alive_servers.discard(sid)
            current = None if self._info is None else self._info.server_id
            # re-handshake a server that came back, or take over when ours left
            rehandshake: list[str] = []
            if alive and current == sid:
                rehandshake = [sid]
            elif not alive and current == sid:
                rehandshake = sorted(self._candidates() - {sid})[:1]
            elif alive and current is not None and current not in self._alive_servers:
                if sid in self._candidates():
                    rehandshake = [sid]
            self._changed.notify_all()
        self._count("server_up" if alive else "server_down")
        log.info("server %s %s", sid, "appeared" if alive else "disappeared")
        cb = self.on_server
        if cb is not None:
            try:
                cb(sid, alive)
            except Exception:
                log.exception("on_server callback raised")
        for target in rehandshake:
            self._start_background_handshake(target)

    def _start_background_handshake(self, server_id: str) -> None:
        with self._lock:
            if server_id in self._handshaking or self._closed:
                return
            self._handshaking.add(server_id)
        thread = threading.Thread(
            target=self._background_handshake,
            args=(server_id,),
            name=f"gendp-handshake-{server_id}",
            daemon=True,
        )
        with self._lock:
            self._threads = [t for t in self._threads if t.is_alive()] + [thread]
        thread.start()

    def _background_handshake(self, server_id: str) -> None:
        try:
            for attempt in range(5):
                with self._lock:
                    if self._closed or server_id not in self._alive_servers:
                        return
                try:
                    self.handshake(server_id, timeout_s=1.0)
                    return
                except IncompatibleServer as e:
                    self._deliver_error(
                        Error(
                            code=INCOMPATIBLE_SERVER,
                            field=e.field,
                            message=str(e),
                            robot_id=self.robot_id,
                            server_id=server_id,
                        )
                    )
                    return
                except (TimeoutError, ServerError, zenoh.ZError) as e:
                    log.info("handshake with %s, attempt %d: %s", server_id, attempt + 1, e)
                    time.sleep(0.2 * (attempt + 1))
        finally:
            with self._lock:
                self._handshaking.discard(server_id)

    # ------------------------------------------------------------------ lifetime
    def close(self) -> None:
        """Undeclare everything this client declared (the session stays open).

        Close the client before its session."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            threads = list(self._threads)
        # a handshake still querying would make closing the session fail ("Already borrowed")
        for t in threads:
            t.join(timeout=5)
        for entity in (
            self._alive_sub,
            self._token,
            self._actions_sub,
            self._errors_sub,
            self._obs_pub,
        ):
            try:
                entity.undeclare()
            except Exception:  # session already closed
                pass

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
