"""A Stream the server ends because it stops ends with UNAVAILABLE (reconnect), not OK."""

from __future__ import annotations

import queue
import threading
import time

import grpc
import pytest
from gendp_protocols.rpc import gendp_v1_pb2 as pb
from gendp_protocols.rpc.convert import observation_to_pb

from tests.conftest import free_port
from tests.e2e.server_fixture import FrameSource

pytestmark = pytest.mark.timeout(180)


def test_stream_ends_unavailable_when_the_server_stops(grpc_checkpoint, server_factory) -> None:
    server = server_factory(grpc_checkpoint, free_port(), server_id="grpc-stop")
    target = f"127.0.0.1:{server.ready_event['grpc_port']}"
    channel = grpc.insecure_channel(target)
    call = channel.stream_stream(
        "/gendp.v1.PolicyService/Stream",
        request_serializer=pb.Observation.SerializeToString,
        response_deserializer=pb.StreamReply.FromString,
    )
    out: queue.Queue[pb.Observation | None] = queue.Queue()

    def requests():
        while (item := out.get()) is not None:
            yield item

    replies = call(requests(), metadata=(("gendp-robot-id", "arm-stop"),))
    got: list[pb.StreamReply] = []
    ended: list[grpc.RpcError] = []

    def read() -> None:
        try:
            for r in replies:
                got.append(r)
        except grpc.RpcError as e:
            ended.append(e)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    source = FrameSource("arm-stop")
    deadline = time.monotonic() + 60
    while not got and time.monotonic() < deadline:
        out.put(observation_to_pb(source.next()))
        time.sleep(0.2)
    assert got and got[0].WhichOneof("reply") == "chunk"
    assert server.terminate() == 0
    reader.join(30)
    out.put(None)
    channel.close()
    assert ended and ended[0].code() == grpc.StatusCode.UNAVAILABLE, ended
