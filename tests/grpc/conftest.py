"""gRPC e2e fixtures: a real ``gendp-server serve`` subprocess serving zenoh and gRPC on loopback."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from gendp_protocols.messages import ActionChunk, Error

from tests.conftest import free_port
from tests.e2e.server_fixture import ServerProcess, make_checkpoint, server_factory  # noqa: F401

ROBOTS = ("arm-g1", "arm-g2", "arm-m", "arm-z")
"""Robots the module server admits (anything else is ``unknown_robot``)."""
MAX_BYTES = 1_000_000


@pytest.fixture(scope="session")
def grpc_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Random tiny checkpoint for 4 cameras of 120x160."""
    return make_checkpoint(tmp_path_factory.mktemp("ckpt_grpc"))


@pytest.fixture(scope="session")
def grpc_server(
    grpc_checkpoint: Path, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[ServerProcess]:
    """One server for every gRPC test module: zenoh on a free port, gRPC on ``.grpc_target``."""
    root = tmp_path_factory.mktemp("grpc_server")
    proc = ServerProcess(
        grpc_checkpoint,
        free_port(),
        root / "server.log",
        server_id="grpc-server",
        extra_args=["--robots", ",".join(ROBOTS), "--max-message-bytes", str(MAX_BYTES)],
    )
    proc.start()
    try:
        proc.wait_ready()
        proc.grpc_target = f"127.0.0.1:{proc.ready_event['grpc_port']}"  # type: ignore[attr-defined]
        yield proc
    finally:
        code = proc.terminate()
        assert code == 0, proc.log_tail()


class Collector:
    """Chunks, their arrival times and errors delivered to one client's callbacks."""

    def __init__(self) -> None:
        self.chunks: list[ActionChunk] = []
        self.received_ns: list[int] = []
        self.errors: list[Error] = []
        self.lock = threading.Lock()

    def on_chunk(self, chunk: ActionChunk) -> None:
        with self.lock:
            self.chunks.append(chunk)
            self.received_ns.append(time.time_ns())

    def on_error(self, err: Error) -> None:
        with self.lock:
            self.errors.append(err)


def wait_for(cond: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.05)
    return cond()
