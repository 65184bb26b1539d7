"""A small fake policy server for the client tests: real zenoh, real protocol, no policy.

In a test: ``FakeServer(session, "srv-a")``. As a process (to be killed and restarted):
``python tests/client/fake_server.py --port P --server-id srv-a`` prints ``READY``.

It answers ``info`` queries with a ServerInfo, answers each observation on ``.../obs``
with an ActionChunk (or an Error, or garbage, depending on the observation's
``episode_id``), and serves ``.../infer``. The chunk proves the frame arrived intact:
``actions[:, 0] = seq`` and ``actions[:, 1]`` = the mean of every camera's colour.
"""

from __future__ import annotations

import argparse
import threading
import time

import numpy as np
import zenoh
from gendp_protocols import (
    ACTION_SPACES,
    ActionChunk,
    CameraFrame,
    Error,
    Keys,
    Observation,
    Proprio,
    ProtocolError,
    ServerInfo,
    decode,
    encode,
)

EPISODE_SEND_ERROR = "please-send-error"
EPISODE_SEND_GARBAGE = "please-send-garbage"
CAMERAS = ["cam_left", "cam_right", "cam_front", "cam_top"]


def make_observation(
    robot_id: str, seq: int, episode_id: str = "ep-0", h: int = 480, w: int = 640
) -> Observation:
    """A real 4-camera RGBD observation (640x480 by default, about 6 MB raw)."""
    rng = np.random.default_rng(seq)
    now = time.time_ns()
    K = np.array([[600.0, 0, w / 2], [0, 600.0, h / 2], [0, 0, 1]])
    cams = [
        CameraFrame(
            name=name,
            capture_time_ns=now,
            color=rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
            depth=rng.integers(300, 2000, (h, w), dtype=np.uint16),
            K=K,
            T_world_camera=np.eye(4),
        )
        for name in CAMERAS
    ]
    return Observation(
        robot_id=robot_id,
        episode_id=episode_id,
        seq=seq,
        capture_time_ns=now,
        cameras=cams,
        proprio=Proprio(joint_pos=np.zeros(14)),
    )


def expected_color_mean(obs: Observation) -> float:
    return float(np.mean([c.color.mean() for c in obs.cameras]))


class FakeServer:
    """Declares info/obs/infer and the liveliness token on ``session``."""

    def __init__(
        self,
        session: zenoh.Session,
        server_id: str,
        keys: Keys = Keys(),
        protocol_version: str = "1.0",
        action_space: str = "joint_pos",
        action_dim: int = 14,
        chunk_horizon: int = 16,
        dt: float = 0.1,
    ) -> None:
        self.session = session
        self.server_id = server_id
        self.keys = keys
        self.info = ServerInfo(
            protocol_version=protocol_version,
            server_id=server_id,
            state="ready",
            policy_name="fake",
            cameras=CAMERAS,
            action_space=action_space,
            action_dim=action_dim,
            chunk_horizon=chunk_horizon,
            dt=dt,
        )
        self.received: list[Observation] = []
        self.robots_seen: list[tuple[str, bool]] = []
        self._lock = threading.Lock()
        self._idle = threading.Condition(self._lock)
        self._in_flight = 0
        self._entities = [
            session.declare_queryable(keys.server_info(server_id), self._tracked(self._on_info)),
            session.declare_subscriber(keys.all_obs(), self._tracked(self._on_obs)),
            session.declare_queryable(keys.all_infer(), self._tracked(self._on_infer)),
            session.liveliness().declare_subscriber(
                keys.all_alive_robots(), self._on_robot, history=True
            ),
        ]
        # the token last: whoever sees it can query info straight away
        self._entities.append(session.liveliness().declare_token(keys.alive_server(server_id)))

    def _tracked(self, fn):  # noqa: ANN001, ANN202
        """Count callbacks in flight, so close() can wait for them (closing a session while
        a callback still uses it fails with "Already borrowed")."""

        def run(arg):  # noqa: ANN001, ANN202
            with self._lock:
                self._in_flight += 1
            try:
                fn(arg)
            finally:
                with self._idle:
                    self._in_flight -= 1
                    self._idle.notify_all()

        return run

    def _on_info(self, query: zenoh.Query) -> None:
        query.reply(query.key_expr, encode(self.info))

    def _on_robot(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.robots_seen.append(
                (str(sample.key_expr).rsplit("/", 1)[-1], sample.kind == zenoh.SampleKind.PUT)
            )

    def chunk_for(self, obs: Observation) -> ActionChunk:
        h, d = self.info.chunk_horizon, self.info.action_dim
        actions = np.zeros((h, d), dtype=np.float32)
        actions[:, 0] = obs.seq
        actions[:, 1] = expected_color_mean(obs)
        actions[:, 2] = np.arange(h)
        return ActionChunk(
            robot_id=obs.robot_id,
            episode_id=obs.episode_id,
            obs_seq=obs.seq,
            obs_capture_time_ns=obs.capture_time_ns,
            start_time_ns=obs.capture_time_ns + round(self.info.dt * 1e9),
            dt=self.info.dt,
            actions=actions,
            action_space=self.info.action_space,
            server_id=self.server_id,
            timings={"fake": 0.1},
        )

    def _decode_obs(self, payload: bytes) -> Observation | Error:
        try:
            return decode(payload, expect=Observation)
        except ProtocolError as e:
            return Error(code=e.code, field=e.field, message=e.detail, server_id=self.server_id)

    def _on_obs(self, sample: zenoh.Sample) -> None:
        robot = self.keys.robot_id_of(str(sample.key_expr))
        msg = self._decode_obs(sample.payload.to_bytes())
        if isinstance(msg, Error):
            self.session.put(self.keys.errors(robot), encode(msg))
            return
        with self._lock:
            self.received.append(msg)
        if msg.episode_id == EPISODE_SEND_ERROR:
            err = Error(
                code="camera_mismatch",
                field="cameras[0].name",
                message="fake server refuses this episode",
                robot_id=robot,
                seq=msg.seq,
                server_id=self.server_id,
            )
            self.session.put(self.keys.errors(robot), encode(err))
        elif msg.episode_id == EPISODE_SEND_GARBAGE:
            self.session.put(self.keys.actions(robot), b"\x93not a chunk")
        else:  # BLOCK like the real server's chunk publisher: DROP loses them under load
            self.session.put(
                self.keys.actions(robot),
                encode(self.chunk_for(msg)),
                congestion_control=zenoh.CongestionControl.BLOCK,
            )

    def _on_infer(self, query: zenoh.Query) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        msg = self._decode_obs(payload)
        if isinstance(msg, Error):
            query.reply_err(encode(msg))
        elif msg.episode_id == EPISODE_SEND_ERROR:
            err = Error(code="not_ready", message="fake server is not ready", seq=msg.seq)
            query.reply_err(encode(err))
        else:
            query.reply(query.key_expr, encode(self.chunk_for(msg)))

    def close(self) -> None:
        for e in reversed(self._entities):
            e.undeclare()
        with self._idle:
            self._idle.wait_for(lambda: self._in_flight == 0, timeout=5)


def main() -> None:
    from gendp_client.session import loopback, open_session

    ap = argparse.ArgumentParser()
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--server-id", default="fake-srv")
    ap.add_argument("--action-space", default="joint_pos", choices=sorted(ACTION_SPACES))
    args = ap.parse_args()
    dim = 14 if args.action_space == "joint_pos" else 20
    with open_session(loopback(args.port, listen=True)) as session:
        FakeServer(session, args.server_id, action_space=args.action_space, action_dim=dim)
        print("READY", flush=True)
        threading.Event().wait()


if __name__ == "__main__":
    main()
