"""The inference worker with the real fields + policy pipeline of a random checkpoint."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from gendp_protocols.codec import encode
from gendp_protocols.keys import Keys
from gendp_protocols.messages import ActionChunk, Error, FieldsDebug, Observation
from gendp_server.service.checkpoint_pipeline import CheckpointPipeline
from gendp_server.service.metrics import ServiceMetrics
from gendp_server.service.pipeline import FrameFeatures
from gendp_server.service.sessions import SessionRegistry
from gendp_server.service.worker import InferenceWorker, WorkerConfig

from tests.e2e.server_fixture import FrameSource, make_checkpoint

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory) -> CheckpointPipeline:
    return CheckpointPipeline.load(make_checkpoint(tmp_path_factory.mktemp("ckpt")))


class Counting:
    """The real pipeline, recording the batch size of every call."""

    def __init__(self, inner: CheckpointPipeline) -> None:
        self.inner = inner
        self.spec = inner.spec
        self.fields_batches: list[int] = []
        self.policy_batches: list[int] = []

    def compute_frames(self, observations: list[Observation]) -> list[FrameFeatures]:
        self.fields_batches.append(len(observations))
        return self.inner.compute_frames(observations)

    def predict(self, histories: list[list[FrameFeatures]]) -> np.ndarray:
        self.policy_batches.append(len(histories))
        return self.inner.predict(histories)


class Recorder:
    """Every frame's ``reply_to``, and the worker's FieldsDebug sink."""

    transport = "test"

    def __init__(self) -> None:
        self.chunks: list[ActionChunk] = []
        self.errors: list[Error] = []
        self.fields_debug: list[FieldsDebug] = []
        self.cond = threading.Condition()

    def chunk(self, chunk: ActionChunk) -> None:
        with self.cond:
            self.chunks.append(chunk)
            self.cond.notify_all()

    def error(self, error: Error) -> None:
        with self.cond:
            self.errors.append(error)
            self.cond.notify_all()

    def fields(self, debug: FieldsDebug) -> None:
        self.fields_debug.append(debug)

    def wait(self, n: int, timeout_s: float = 30) -> None:
        with self.cond:
            assert self.cond.wait_for(
                lambda: len(self.chunks) + len(self.errors) >= n, timeout_s
            ), (self.chunks, self.errors)


def _worker(pipe, reg: SessionRegistry, rec: Recorder, debug: bool = False) -> InferenceWorker:
    config = WorkerConfig(8, 0.05, 0.8, debug)
    return InferenceWorker(pipe, reg, ServiceMetrics("t"), "t", config, publish_fields=rec.fields)


def test_waiting_robots_share_one_batch_and_fields_are_computed_once(pipeline) -> None:
    pipe = Counting(pipeline)
    reg = SessionRegistry(pipe.spec.obs_horizon, pipe.spec.obs_interval_s, 60)
    rec = Recorder()
    sources = {r: FrameSource(r, seed=i) for i, r in enumerate(("a", "b", "c"))}
    t0 = time.time_ns()
    for src in sources.values():
        reg.receive(src.next(t0), time.time_ns(), 1.0, rec)
    worker = _worker(pipe, reg, rec, debug=True)
    worker.start()
    try:
        rec.wait(3)
        assert pipe.fields_batches == [3] and pipe.policy_batches == [3]
        assert sorted(c.robot_id for c in rec.chunks) == ["a", "b", "c"]
        assert all(c.timings["batch_size"] == 3 for c in rec.chunks)
        assert all(c.start_time_ns == t0 + 50_000_000 for c in rec.chunks)  # action offset
        assert all(c.expires_time_ns == c.start_time_ns + 800_000_000 for c in rec.chunks)
        assert [d.points.shape for d in rec.fields_debug] == [(64, 3)] * 3
        # robot a's next step, 100 ms later: only the new frame needs fields
        reg.receive(sources["a"].next(t0 + 100_000_000), time.time_ns(), 1.0, rec)
        rec.wait(4)
        assert pipe.fields_batches == [3, 1] and pipe.policy_batches == [3, 1]
        assert rec.chunks[-1].robot_id == "a" and rec.chunks[-1].obs_seq == 1
    finally:
        worker.stop()
    assert not worker.alive and not rec.errors


def test_one_robots_failure_does_not_cost_the_others_their_chunks(pipeline) -> None:
    pipe = Counting(pipeline)
    reg = SessionRegistry(pipe.spec.obs_horizon, pipe.spec.obs_interval_s, 60)
    rec = Recorder()
    for r in ("good-1", "good-2"):
        reg.receive(FrameSource(r).next(), time.time_ns(), 1.0, rec)
    bad = FrameSource("bad").next()
    empty = [c.model_copy(update={"depth": np.zeros_like(c.depth)}) for c in bad.cameras]
    reg.receive(bad.model_copy(update={"cameras": empty}), time.time_ns(), 1.0, rec)
    worker = _worker(pipe, reg, rec)
    worker.start()
    try:
        rec.wait(3)
    finally:
        worker.stop()
    assert sorted(c.robot_id for c in rec.chunks) == ["good-1", "good-2"]
    (err,) = rec.errors
    assert (err.code, err.field, err.robot_id) == ("inference_failed", "fields", "bad")
    assert "EmptyPointCloud" in err.message
    # the batch of three failed, then each robot was retried alone
    assert pipe.fields_batches[0] == 3 and sorted(pipe.fields_batches[1:]) == [1, 1, 1]


@pytest.mark.parametrize("window_s, batches", [(0.0, [1, 1]), (1.0, [2])])
def test_batch_window_waits_for_robots_about_to_send(pipeline, window_s, batches) -> None:
    pipe = Counting(pipeline)
    reg = SessionRegistry(pipe.spec.obs_horizon, pipe.spec.obs_interval_s, 60)
    rec = Recorder()
    a, b = FrameSource("a"), FrameSource("b", seed=3)
    config = WorkerConfig(8, 0.0, 0.8, batch_window_s=window_s)
    worker = InferenceWorker(pipe, reg, ServiceMetrics("t"), "t", config)
    worker.start()
    try:
        for i in range(3):  # both robots stream at a steady period...
            reg.receive(a.next(), time.time_ns(), 1.0, rec)
            reg.receive(b.next(), time.time_ns(), 1.0, rec)
            rec.wait(2 * (i + 1))
            time.sleep(0.1)
        pipe.policy_batches.clear()
        reg.receive(a.next(), time.time_ns(), 1.0, rec)  # ...a's next frame is first,
        time.sleep(0.2)
        reg.receive(b.next(), time.time_ns(), 1.0, rec)  # b's follows 200 ms later
        rec.wait(8)
    finally:
        worker.stop()
    assert pipe.policy_batches == batches


class WireRecorder(Recorder):
    """Delivers like the zenoh side: every chunk is encoded and its key built."""

    def chunk(self, chunk: ActionChunk) -> None:
        Keys().actions(chunk.robot_id)
        encode(chunk)
        super().chunk(chunk)

    def error(self, error: Error) -> None:
        encode(error)
        super().error(error)


@pytest.mark.parametrize(
    "bad_robot, capture_time_ns, field",
    [("bad", 2**64 - 1, "capture_time_ns"), ("*", None, "deliver")],
)
def test_ten_good_robots_get_their_chunks_beside_one_that_cannot_be_delivered(
    pipeline, bad_robot, capture_time_ns, field
) -> None:
    """Issue 16 item 1: after the batched forward, chunk build, encode and key are isolated
    per robot (these frames bypass the intake, which refuses both today)."""
    pipe = Counting(pipeline)
    reg = SessionRegistry(pipe.spec.obs_horizon, pipe.spec.obs_interval_s, 60)
    rec = WireRecorder()
    metrics = ServiceMetrics("t")
    for i in range(10):
        reg.receive(FrameSource(f"good-{i}", seed=i).next(), time.time_ns(), 1.0, rec)
    reg.receive(FrameSource(bad_robot).next(capture_time_ns), time.time_ns(), 1.0, rec)
    worker = InferenceWorker(pipe, reg, metrics, "t", WorkerConfig(16, 0.05, 0.8))
    worker.start()
    try:
        rec.wait(11)
    finally:
        worker.stop()
    assert pipe.policy_batches[0] == 11  # one batch
    assert sorted(c.robot_id for c in rec.chunks) == sorted(f"good-{i}" for i in range(10))
    (err,) = rec.errors
    assert (err.code, err.field, err.robot_id) == ("inference_failed", field, bad_robot)
    assert metrics.counters()["inference_failures"] == 1
    assert metrics.counters()["chunks_published"] == 10


def test_a_frame_gone_stale_in_the_queue_is_answered_stale_not_served(pipeline) -> None:
    """Issue 16 item 5: staleness is checked again when the worker takes a job."""
    pipe = Counting(pipeline)
    reg = SessionRegistry(pipe.spec.obs_horizon, pipe.spec.obs_interval_s, 60)
    rec = Recorder()
    metrics = ServiceMetrics("t")
    reg.receive(FrameSource("late").next(time.time_ns() - 2 * 10**9), time.time_ns(), 1.0, rec)
    reg.receive(FrameSource("fresh").next(), time.time_ns(), 1.0, rec)
    config = WorkerConfig(8, 0.0, 0.8, max_obs_age_s=0.5)
    worker = InferenceWorker(pipe, reg, metrics, "t", config)
    worker.start()
    try:
        rec.wait(2)
    finally:
        worker.stop()
    assert [c.robot_id for c in rec.chunks] == ["fresh"]
    (err,) = rec.errors
    assert (err.code, err.field, err.robot_id, err.seq) == ("stale", "capture_time_ns", "late", 0)
    assert metrics.counters()["frames_dropped_stale"] == 1
    assert pipe.fields_batches == [1]  # the stale frame's fields were never computed


def test_served_frames_release_their_images_and_the_bytes_gauge_follows(pipeline) -> None:
    reg = SessionRegistry(pipeline.spec.obs_horizon, pipeline.spec.obs_interval_s, 60)
    rec = Recorder()
    metrics = ServiceMetrics("t")
    source = FrameSource("r")
    reg.receive(source.next(), time.time_ns(), 1.0, rec)
    before = reg.session("r").history_bytes()
    worker = InferenceWorker(pipeline, reg, metrics, "t", WorkerConfig(8, 0.0, 0.8))
    worker.start()
    try:
        rec.wait(1)
    finally:
        worker.stop()
    (frame,) = reg.session("r").ring
    assert frame.obs is None and frame.features is not None
    after = reg.session("r").history_bytes()
    assert after < before / 10
    gauge = metrics.registry.get_sample_value("gendp_history_bytes", {"robot_id": "r"})
    assert gauge == after


def test_take_pending_is_round_robin_across_robots() -> None:
    """A robot just served waits behind one that has not been, even when the other's
    (superseding) frame arrived later: first-come order let a fast robot starve it."""
    reg = SessionRegistry(obs_horizon=2, obs_interval_s=0.1, idle_s=60)
    sources = {r: FrameSource(r, image_size=(8, 8), n_cameras=1) for r in "ab"}
    reg.receive(sources["a"].next(), 1, 0.0, None)
    reg.receive(sources["b"].next(), 2, 0.0, None)
    with reg.cond:
        ((first, _f),) = reg.take_pending(1, set())
    reg.release([first.robot_id])
    reg.receive(sources["a"].next(), 3, 0.0, None)  # a sends again at once...
    reg.receive(sources["b"].next(), 4, 0.0, None)  # ...b's newer frame replaces its waiting one
    with reg.cond:
        ((second, _f),) = reg.take_pending(1, set())
    assert (first.robot_id, second.robot_id) == ("a", "b")
