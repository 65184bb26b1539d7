"""The fake server runs in its own process: kill it, restart it, the client follows."""

from __future__ import annotations

import queue
import subprocess
import sys
import time
from pathlib import Path

from gendp_client import PolicyClient, loopback, open_session
from gendp_protocols import ActionChunk

from tests.client.fake_server import make_observation

FAKE_SERVER = Path(__file__).with_name("fake_server.py")
ROBOT = "aloha-restart"


def start_server(port: int, server_id: str) -> subprocess.Popen[str]:
    proc = subprocess.Popen(
        [sys.executable, str(FAKE_SERVER), "--port", str(port), "--server-id", server_id],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()  # blocks until READY (or the process died)
    assert line.strip() == "READY", f"fake server did not start (rc={proc.poll()})"
    return proc


def next_chunk(client: PolicyClient, chunks: queue.Queue[ActionChunk], seq0: int) -> ActionChunk:
    """Publish small observations until a chunk answers one of them."""
    deadline = time.monotonic() + 15
    seq = seq0
    while time.monotonic() < deadline:
        client.publish(make_observation(ROBOT, seq, h=48, w=64))
        try:
            chunk = chunks.get(timeout=0.3)
        except queue.Empty:
            seq += 1
            continue
        assert seq0 <= chunk.obs_seq <= seq
        return chunk
    raise AssertionError("no chunk within 15 s")


def wait_for(
    events: queue.Queue[tuple[str, bool]], want: tuple[str, bool], timeout_s: float
) -> None:
    deadline = time.monotonic() + timeout_s
    seen = []
    while time.monotonic() < deadline:
        try:
            ev = events.get(timeout=max(0.01, deadline - time.monotonic()))
        except queue.Empty:
            break
        seen.append(ev)
        if ev == want:
            return
    raise AssertionError(f"expected {want}, saw {seen}")


def test_client_sees_server_die_and_come_back(port: int) -> None:
    chunks: queue.Queue[ActionChunk] = queue.Queue()
    events: queue.Queue[tuple[str, bool]] = queue.Queue()
    server = start_server(port, "srv-proc")
    try:
        with (
            open_session(loopback(port)) as session,
            PolicyClient(
                session,
                ROBOT,
                on_chunk=chunks.put,
                on_server=lambda sid, alive: events.put((sid, alive)),
            ) as client,
        ):
            info = client.connect(timeout_s=10)
            assert info.server_id == "srv-proc"
            wait_for(events, ("srv-proc", True), 5)
            assert next_chunk(client, chunks, 0).server_id == "srv-proc"

            server.kill()  # no goodbye: zenoh notices the dead link
            server.wait(timeout=10)
            wait_for(events, ("srv-proc", False), 15)
            assert not client.server_alive

            server = start_server(port, "srv-proc")
            wait_for(events, ("srv-proc", True), 20)  # the client reconnects by itself
            deadline = time.monotonic() + 10
            while client.counters["handshakes"] < 2 and time.monotonic() < deadline:
                time.sleep(0.05)
            assert client.counters["handshakes"] == 2
            assert client.server_alive
            while not chunks.empty():
                chunks.get()
            assert next_chunk(client, chunks, 1000).obs_seq >= 1000
    finally:
        server.kill()
        server.wait(timeout=10)
