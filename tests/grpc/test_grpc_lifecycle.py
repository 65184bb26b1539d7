"""Server lifecycle over gRPC: the health probe follows the server state (NOT_SERVING while
warming, SERVING when ready), a killed server is seen leaving and its restart coming back
(``on_server``), streaming resumes, and SIGTERM ends it cleanly."""

from __future__ import annotations

import threading
import time

import grpc
import pytest
from gendp_client.grpc_client import GrpcPolicyClient, channel_options
from gendp_protocols.rpc import gendp_v1_pb2 as pb
from gendp_protocols.rpc import gendp_v1_pb2_grpc as pb_grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc

from tests.conftest import free_port
from tests.e2e.server_fixture import FrameSource
from tests.grpc.conftest import Collector, wait_for

pytestmark = pytest.mark.timeout(180)

SERVING = health_pb2.HealthCheckResponse.SERVING
NOT_SERVING = health_pb2.HealthCheckResponse.NOT_SERVING


class HealthWatcher:
    """Polls ``Check("")`` and ``GetInfo`` on a plain channel; records (status, state) pairs."""

    def __init__(self, target: str) -> None:
        # the client's options: reconnect backoff capped at 1 s. With gRPC's default (growing
        # towards 2 min) the channel was still backing off from the dead server while the
        # restart warmed up, and every poll of the warming phase failed fast (UNAVAILABLE)
        self.channel = grpc.insecure_channel(target, options=channel_options())
        self.health = health_pb2_grpc.HealthStub(self.channel)
        self.stub = pb_grpc.PolicyServiceStub(self.channel)
        self.seen: list[tuple[str, str]] = []
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._stop.wait(0.05):
            try:
                status = self.health.Check(health_pb2.HealthCheckRequest(service=""), timeout=1)
                name = health_pb2.HealthCheckResponse.ServingStatus.Name(status.status)
                state = self.stub.GetInfo(pb.GetInfoRequest(), timeout=1).state
                # the state may move on between the two calls: check again
                again = self.health.Check(health_pb2.HealthCheckRequest(service=""), timeout=1)
                if again.status == status.status:
                    self.seen.append((name, state))
            except grpc.RpcError as e:
                self.seen.append((e.code().name, ""))

    def close(self) -> None:
        self._stop.set()
        self.thread.join(5)
        self.channel.close()


def test_health_follows_state_killed_server_leaves_restart_comes_back(
    grpc_checkpoint, server_factory, port
) -> None:
    gport = free_port()
    target = f"127.0.0.1:{gport}"
    args = ["--grpc-port", str(gport)]
    events: list[tuple[str, bool]] = []
    lock = threading.Lock()

    def on_server(server_id: str, alive: bool) -> None:
        with lock:
            events.append((server_id, alive))

    first = server_factory(grpc_checkpoint, port, server_id="phoenix", extra_args=args,
                           env={"GENDP_SERVER_WARMUP_ITERATIONS": "0"})  # fmt: skip
    col = Collector()
    client = GrpcPolicyClient(target, "arm-k", on_chunk=col.on_chunk, on_server=on_server,
                              health_period_s=0.1)  # fmt: skip
    client.connect(timeout_s=15)
    source = FrameSource("arm-k")
    assert client.infer(source.next(), timeout_s=10).server_id == "phoenix"
    assert wait_for(lambda: ("phoenix", True) in events, 5), events
    first.kill()  # SIGKILL: no clean shutdown
    assert wait_for(lambda: events[-1] == ("phoenix", False), 10), events
    assert not client.server_alive

    # the restart warms up: the probe must say NOT_SERVING until ready. 40 warm-up
    # iterations, so the warming phase outlasts a few of the watcher's polls however
    # loaded the box (with the default 2 it was missed once with both cores busy)
    watcher = HealthWatcher(target)
    second = server_factory(grpc_checkpoint, port, server_id="phoenix", extra_args=args,
                            wait=False, env={"GENDP_SERVER_WARMUP_ITERATIONS": "40"})  # fmt: skip
    second.wait_ready()
    assert wait_for(lambda: events[-1] == ("phoenix", True), 10), events
    assert wait_for(lambda: watcher.seen and watcher.seen[-1] == ("SERVING", "ready"), 5)
    seen = list(watcher.seen)
    assert ("NOT_SERVING", "warming") in seen, seen
    assert all(state == "ready" for status, state in seen if status == "SERVING"), seen
    assert all(
        status == "NOT_SERVING" for status, state in seen if state in ("starting", "warming")
    )

    # streaming resumes with the new process
    n = len(col.chunks)
    for _ in range(30):
        client.publish(source.next())
        time.sleep(1 / 30)
    assert wait_for(lambda: len(col.chunks) > n, 10)
    assert col.chunks[-1].server_id == "phoenix"

    # SIGTERM with frames in flight: exits 0, the probe stops saying SERVING
    for _ in range(5):
        client.publish(source.next())
    code = second.terminate(timeout_s=30)
    assert code == 0, second.log_tail()
    assert wait_for(lambda: events[-1] == ("phoenix", False), 10), events
    assert wait_for(lambda: watcher.seen[-1][0] != "SERVING", 5)
    watcher.close()
    client.close()
    logged = [e["event"] for e in second.events()]
    assert logged.index("grpc_listening") < logged.index("warmed_up") < logged.index("ready")
    assert logged[-1] == "stopped"
