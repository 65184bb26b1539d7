"""A real ``gendp-server serve`` subprocess on a free loopback port, for end-to-end tests.

Reuse from any e2e test module::

    from tests.e2e.server_fixture import ServerProcess, make_checkpoint, FrameSource
    pytest_plugins = ["tests.e2e.server_fixture"]   # or import the fixtures below

Fixtures: ``small_checkpoint`` (session: random tiny policy, 4 cameras 120x160),
``server_factory`` (function: ``server_factory(checkpoint, port, **flags)`` starts a server
and waits for ``ready``; every server it started is stopped at the end of the test).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from gendp_protocols.messages import Observation
from gendp_protocols.synthetic import synthetic_observation

SMALL_IMAGE = (120, 160)
FULL_IMAGE = (480, 640)
CAMERAS = tuple(f"camera_{i}" for i in range(4))
"""The camera names :func:`gendp_protocols.synthetic.synthetic_observation` uses."""


def make_checkpoint(
    out_dir: Path,
    image_size: tuple[int, int] = SMALL_IMAGE,
    cameras: tuple[str, ...] = CAMERAS,
    **kwargs: Any,
) -> Path:
    """A random-weight ``tiny`` checkpoint (rgb backbone, K=64) for these cameras."""
    from gendp_server.policy.testing import create_random_checkpoint

    return create_random_checkpoint(
        out_dir, preset="tiny", cameras=cameras, image_size=image_size, **kwargs
    )


class FrameSource:
    """Synthetic 4-camera observations for one robot, restamped for every ``next()``.

    A few textured scenes are made once (rendering them costs more than serving them)
    and cycled, with fresh ``seq`` and capture times.
    """

    def __init__(
        self,
        robot_id: str,
        image_size: tuple[int, int] = SMALL_IMAGE,
        n_cameras: int = 4,
        episode_id: str = "ep0",
        variants: int = 3,
        seed: int = 0,
    ) -> None:
        self.robot_id = robot_id
        self.episode_id = episode_id
        self.seq = 0
        self._scenes = [
            synthetic_observation(n_cameras, *image_size, seed=seed + i, robot_id=robot_id)
            for i in range(variants)
        ]

    def next(self, capture_time_ns: int | None = None) -> Observation:
        t = time.time_ns() if capture_time_ns is None else capture_time_ns
        base = self._scenes[self.seq % len(self._scenes)]
        cams = [c.model_copy(update={"capture_time_ns": t}) for c in base.cameras]
        obs = base.model_copy(
            update={
                "robot_id": self.robot_id,
                "episode_id": self.episode_id,
                "seq": self.seq,
                "capture_time_ns": t,
                "cameras": cams,
            }
        )
        self.seq += 1
        return obs


def stream_frames(
    clients: list[tuple[Any, FrameSource]],
    seconds: float,
    hz: float = 30.0,
    until: Callable[[], bool] | None = None,
    max_seconds: float = 60.0,
):
    """Publish a frame per (client, source) every 1/hz s for ``seconds``; with ``until``,
    go on past ``seconds`` until it is true (at most ``max_seconds`` in all).

    ``until`` keeps a test about *what* comes back independent of how fast a loaded box
    serves it: a quiet machine stops at ``seconds``, a busy one streams a little longer.
    Works with any client that has ``robot_id`` and ``publish`` (zenoh or gRPC); returns
    the seqs sent per robot.
    """
    sent: dict[str, list[int]] = {c.robot_id: [] for c, _ in clients}
    period = 1.0 / hz
    t_next = time.monotonic()
    end = t_next + seconds
    hard_end = t_next + max(seconds, max_seconds)
    while (now := time.monotonic()) < end or (until is not None and now < hard_end and not until()):
        for client, source in clients:
            obs = source.next()
            client.publish(obs)
            sent[client.robot_id].append(obs.seq)
        t_next += period
        time.sleep(max(0.0, t_next - time.monotonic()))
    return sent


class ServerProcess:
    """``python -m gendp_server.cli serve`` listening on ``tcp/127.0.0.1:PORT``.

    Logs (JSON lines) go to ``log_path``; :meth:`wait_ready` watches them for the
    ``ready`` event, whose fields it returns (``metrics_port`` among them).
    """

    def __init__(
        self,
        checkpoint: Path,
        port: int,
        log_path: Path,
        server_id: str = "test-server",
        extra_args: list[str] | None = None,
        env: dict[str, str] | None = None,
    ) -> None:
        self.checkpoint = Path(checkpoint)
        self.port = port
        self.server_id = server_id
        self.log_path = Path(log_path)
        self.args = [
            sys.executable,
            "-m",
            "gendp_server.cli",
            "serve",
            "--checkpoint",
            str(checkpoint),
            "--server-id",
            server_id,
            "--listen",
            f"tcp/127.0.0.1:{port}",
            "--metrics-port",
            "0",
            "--metrics-addr",
            "127.0.0.1",
            "--grpc-port",  # gRPC on a free port (the ready event's grpc_port), not 50051
            "0",
            *(extra_args or []),
        ]
        self.env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        self.proc: subprocess.Popen[bytes] | None = None
        self.ready_event: dict[str, Any] | None = None

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def start(self) -> ServerProcess:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(
            self.args, stdout=log, stderr=subprocess.STDOUT, env=self.env, start_new_session=True
        )
        log.close()
        return self

    def events(self) -> list[dict[str, Any]]:
        """Every JSON log line so far."""
        out = []
        if not self.log_path.exists():
            return out
        for line in self.log_path.read_text(errors="replace").splitlines():
            if line.startswith("{"):
                try:
                    out.append(json.loads(line))
                except json.JSONDecodeError:
                    pass
        return out

    def log_tail(self, n: int = 40) -> str:
        if not self.log_path.exists():
            return "(no log)"
        return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])

    def wait_ready(self, timeout_s: float = 90.0) -> dict[str, Any]:
        assert self.proc is not None, "start() first"
        deadline = time.monotonic() + timeout_s
        seen = 0
        while time.monotonic() < deadline:
            events = self.events()
            for e in events[seen:]:
                if e.get("event") == "ready":
                    self.ready_event = e
                    return e
            seen = len(events)
            if self.proc.poll() is not None:
                raise RuntimeError(
                    f"server exited with {self.proc.returncode} before ready:\n{self.log_tail()}"
                )
            time.sleep(0.1)
        raise TimeoutError(f"server not ready after {timeout_s} s:\n{self.log_tail()}")

    @property
    def metrics_url(self) -> str:
        assert self.ready_event is not None
        return f"http://127.0.0.1:{self.ready_event['metrics_port']}/metrics"

    def terminate(self, timeout_s: float = 30.0) -> int:
        """SIGTERM and wait; returns the exit code (kills after ``timeout_s``)."""
        if self.proc is None or self.proc.poll() is not None:
            return -1 if self.proc is None else self.proc.returncode
        self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
            raise

    def kill(self) -> None:
        """SIGKILL (a crash: nothing is cleaned up by the server)."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)


@pytest.fixture(scope="session")
def small_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Random tiny checkpoint for 4 cameras of 120x160."""
    return make_checkpoint(tmp_path_factory.mktemp("ckpt_small"))


@pytest.fixture
def server_factory(tmp_path: Path) -> Iterator[Callable[..., ServerProcess]]:
    """``server_factory(checkpoint, port, server_id=..., extra_args=[...], wait=True,
    ready_timeout_s=90)``."""
    started: list[ServerProcess] = []

    def start(
        checkpoint: Path,
        port: int,
        server_id: str = "test-server",
        extra_args: list[str] | None = None,
        env: dict[str, str] | None = None,
        wait: bool = True,
        ready_timeout_s: float = 90.0,
    ) -> ServerProcess:
        n = len(started)
        server = ServerProcess(
            checkpoint, port, tmp_path / f"server_{n}.log", server_id, extra_args, env
        )
        started.append(server)
        server.start()
        if wait:
            server.wait_ready(ready_timeout_s)
        return server

    yield start
    for s in started:
        try:
            s.terminate(timeout_s=15)
        except Exception:
            s.kill()
