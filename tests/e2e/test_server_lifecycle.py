"""Server lifecycle over zenoh: crash and restart, SIGTERM, health check, a full-size frame."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from gendp_client.policy_client import PolicyClient
from gendp_client.session import loopback, open_session
from gendp_protocols.codec import decode
from gendp_protocols.keys import Keys
from gendp_protocols.messages import FieldsDebug

from tests.e2e.server_fixture import (
    FULL_IMAGE,
    FrameSource,
    make_checkpoint,
)

pytestmark = pytest.mark.timeout(240)


def dockerfile_healthcheck() -> list[str]:
    """The Dockerfile's ``HEALTHCHECK ... CMD [...]``, with this venv's console script."""
    text = (Path(__file__).resolve().parents[2] / "Dockerfile").read_text().replace("\\\n", " ")
    cmd = json.loads(re.search(r"HEALTHCHECK[^\n]*?CMD (\[.*?\])", text).group(1))
    assert cmd[0] == "gendp-server"
    return [str(Path(sys.executable).parent / "gendp-server"), *cmd[1:]]


def _wait(cond, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.05)
    return cond()


def test_killed_server_leaves_restarted_comes_back_sigterm_exits_zero(
    small_checkpoint, server_factory, port
) -> None:
    events: list[tuple[str, bool]] = []
    lock = threading.Lock()

    def on_server(server_id: str, alive: bool) -> None:
        with lock:
            events.append((server_id, alive))

    first = server_factory(small_checkpoint, port, server_id="phoenix")
    chunks = []
    with open_session(loopback(port)) as session:
        client = PolicyClient(session, "arm-k", on_chunk=chunks.append, on_server=on_server)
        client.connect(timeout_s=15)
        source = FrameSource("arm-k")
        assert client.infer(source.next(), timeout_s=10).server_id == "phoenix"
        first.kill()  # SIGKILL: no clean shutdown, zenoh sees the link drop
        assert _wait(lambda: ("phoenix", False) in events, 15), events
        assert not client.server_alive
        second = server_factory(small_checkpoint, port, server_id="phoenix")
        assert _wait(lambda: events[-1] == ("phoenix", True), 30), events
        assert _wait(lambda: client.info is not None and client.server_alive, 15)
        # streaming resumes with the new process
        n = len(chunks)
        for _ in range(30):
            client.publish(source.next())
            time.sleep(1 / 30)
        assert _wait(lambda: len(chunks) > n, 10)
        # SIGTERM with frames in flight: finishes, withdraws its token, exits 0
        for _ in range(5):
            client.publish(source.next())
        code = second.terminate(timeout_s=30)
        assert code == 0, second.log_tail()
        assert _wait(lambda: events[-1] == ("phoenix", False), 10), events
        client.close()
    logged = [e["event"] for e in second.events()]
    assert logged.index("signal") < logged.index("stopped")
    assert logged[-1] == "stopped"


def test_full_size_frame_health_check_and_debug_fields(tmp_path, server_factory, port) -> None:
    ckpt = make_checkpoint(tmp_path / "full", image_size=FULL_IMAGE)
    server = server_factory(ckpt, port, server_id="full", extra_args=["--debug-fields"])
    # the image's HEALTHCHECK command, configured the way a container is: by environment
    env = {
        **os.environ,
        "GENDP_SERVER_SERVER_ID": "full",
        "GENDP_SERVER_CHECKPOINT": str(ckpt),
        "GENDP_SERVER_ZENOH__LISTEN": f'["tcp/0.0.0.0:{port}"]',
    }
    health = subprocess.run(
        dockerfile_healthcheck(), capture_output=True, text=True, timeout=60, env=env
    )
    assert health.returncode == 0, health.stderr
    assert '"state": "ready"' in health.stdout
    health = subprocess.run(
        [sys.executable, "-m", "gendp_server.cli", "health", "--metrics-url", server.metrics_url],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert health.returncode == 0 and health.stdout.strip() == "ready", health.stderr
    wrong = subprocess.run(
        [sys.executable, "-m", "gendp_server.cli", "health", "--server-id", "nobody",
         "--connect", f"tcp/127.0.0.1:{port}", "--timeout", "1"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert wrong.returncode == 1

    debug: list[FieldsDebug] = []
    with open_session(loopback(port)) as session:
        sub = session.declare_subscriber(
            Keys().fields("arm-f"),
            lambda s: debug.append(decode(s.payload.to_bytes(), expect=FieldsDebug)),
        )
        client = PolicyClient(session, "arm-f")
        info = client.connect(timeout_s=15)
        assert tuple(info.image_size) == FULL_IMAGE
        source = FrameSource("arm-f", image_size=FULL_IMAGE, variants=1)
        obs = source.next()
        assert obs.cameras[0].color.shape == (480, 640, 3)
        chunk = client.infer(obs, timeout_s=30)
        assert chunk.obs_seq == obs.seq and chunk.actions.shape == (15, 14)
        assert np.isfinite(chunk.actions).all()
        assert _wait(lambda: len(debug) == 1, 10)
        sub.undeclare()
        client.close()
    d = debug[0]
    assert d.obs_seq == obs.seq and d.points.shape == (64, 3) and d.semantic.shape == (64, 2)
    assert d.channels == ["reference_0", "reference_1"]
    text = urllib.request.urlopen(server.metrics_url, timeout=5).read().decode()
    assert 'gendp_chunks_published_total{mode="request"} 1.0' in text
