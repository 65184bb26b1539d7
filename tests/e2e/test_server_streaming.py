"""A real server subprocess streaming chunks to PolicyClients over zenoh on loopback."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import pytest
from gendp_client.policy_client import PolicyClient
from gendp_client.session import loopback, open_session
from gendp_protocols.messages import ActionChunk

from tests.conftest import free_port
from tests.e2e.server_fixture import FrameSource, ServerProcess, make_checkpoint, stream_frames

pytestmark = pytest.mark.timeout(180)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    root = tmp_path_factory.mktemp("stream")
    ckpt = make_checkpoint(root / "ckpt")
    proc = ServerProcess(ckpt, free_port(), root / "server.log", server_id="stream-server")
    proc.start()
    try:
        proc.wait_ready()
        yield proc
    finally:
        code = proc.terminate()
        assert code == 0, proc.log_tail()


class Collector:
    def __init__(self) -> None:
        self.chunks: list[ActionChunk] = []
        self.received_ns: list[int] = []
        self.errors: list = []
        self.lock = threading.Lock()

    def on_chunk(self, chunk: ActionChunk) -> None:
        with self.lock:
            self.chunks.append(chunk)
            self.received_ns.append(time.time_ns())

    def on_error(self, err) -> None:
        with self.lock:
            self.errors.append(err)


def test_stream_at_30hz_gets_chunks_with_increasing_times(server: ServerProcess) -> None:
    col = Collector()
    with open_session(loopback(server.port)) as session:
        client = PolicyClient(session, "arm-a", on_chunk=col.on_chunk, on_error=col.on_error)
        info = client.connect(timeout_s=15)
        assert info.state == "ready" and info.server_id == "stream-server"
        assert info.cameras == [f"camera_{i}" for i in range(4)]
        assert tuple(info.image_size) == (120, 160)
        source = FrameSource("arm-a")
        # 4 s at 30 Hz; a loaded box streams on until it has answered 30 frames
        sent = stream_frames([(client, source)], seconds=4.0, until=lambda: len(col.chunks) >= 30)
        time.sleep(1.0)  # the last chunks
        client.close()
    assert all(e.code == "stale" for e in col.errors), col.errors  # waited > max age
    chunks = col.chunks
    # 120 frames at 30 Hz: the server answers most of them (latest wins when it is busy)
    assert len(chunks) >= 30, f"only {len(chunks)} chunks for {len(sent['arm-a'])} frames"
    seqs = [c.obs_seq for c in chunks]
    assert seqs == sorted(set(seqs)), "chunks must answer ever newer observations"
    assert set(seqs) <= set(sent["arm-a"])
    starts = [c.start_time_ns for c in chunks]
    assert all(b > a for a, b in zip(starts, starts[1:]))
    for c, recv in zip(chunks, col.received_ns):
        assert c.robot_id == "arm-a" and c.episode_id == "ep0"
        assert c.server_id == "stream-server"
        assert c.start_time_ns == c.obs_capture_time_ns  # tiny checkpoint: action offset 0
        assert c.expires_time_ns == c.start_time_ns + round(8 * 0.1 * 1e9)
        assert c.dt == pytest.approx(0.1)
        assert c.actions.shape == (15, 14)  # horizon 16 from obs_horizon - 1
        assert c.action_space == "joint_pos"
        for stage in ("decode", "queue", "fields", "policy", "server_total"):
            assert c.timings[stage] >= 0.0, stage
        assert c.obs_capture_time_ns < recv


def test_two_robots_each_get_their_own_chunks(server: ServerProcess) -> None:
    cols = {"arm-l": Collector(), "arm-r": Collector()}
    with open_session(loopback(server.port)) as session:
        clients = [
            PolicyClient(session, r, on_chunk=cols[r].on_chunk, on_error=cols[r].on_error)
            for r in cols
        ]
        for c in clients:
            c.connect(timeout_s=15)
        sources = [FrameSource(r, episode_id=f"ep-{r}", seed=7) for r in cols]
        sent = stream_frames(
            list(zip(clients, sources)),
            seconds=3.0,
            until=lambda: all(len(c.chunks) >= 5 for c in cols.values()),
        )
        time.sleep(1.0)
        for c in clients:
            c.close()
    batch_sizes = []
    for robot, col in cols.items():
        assert all(e.code == "stale" for e in col.errors), col.errors  # waited > max age
        # 3 s at 30 Hz: a loaded 2-core box serves a batch of two every ~0.3 s or faster.
        assert len(col.chunks) >= 5, f"{robot}: {len(col.chunks)} chunks"
        assert all(c.robot_id == robot and c.episode_id == f"ep-{robot}" for c in col.chunks)
        seqs = [c.obs_seq for c in col.chunks]
        assert seqs == sorted(set(seqs)) and set(seqs) <= set(sent[robot])
        batch_sizes += [c.timings["batch_size"] for c in col.chunks]
    assert max(batch_sizes) <= 2


def test_new_episode_resets_history_and_metrics_count_it(server: ServerProcess) -> None:
    col = Collector()
    with open_session(loopback(server.port)) as session:
        client = PolicyClient(session, "arm-e", on_chunk=col.on_chunk, on_error=col.on_error)
        client.connect(timeout_s=15)
        before = client.refresh_info().counters.get("episodes", 0)
        for ep in ("first", "second"):
            source = FrameSource("arm-e", episode_id=ep)
            for _ in range(5):
                chunk = client.infer(source.next(), timeout_s=10)
                assert chunk.episode_id == ep
        after = client.refresh_info().counters
        client.close()
    assert after["episodes"] - before == 2
    assert after["chunks_published"] >= 10
    import urllib.request

    text = urllib.request.urlopen(server.metrics_url, timeout=5).read().decode()
    for name in (
        'gendp_stage_seconds_bucket{le="0.05",stage="fields"}',
        'gendp_stage_seconds_count{stage="policy"}',
        'gendp_chunks_published_total{mode="request"}',
        "gendp_frames_received_total",
        "gendp_sessions",
    ):
        assert name in text, name
    assert 'gendp_ready{server_id="stream-server"} 1.0' in text
