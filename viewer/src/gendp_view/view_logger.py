"""Protocol messages -> rerun entities.

Entity layout (all on the ``capture_time`` timestamp timeline plus the ``seq`` sequence):

==========================================  ==============================================
``world/cameras/{cam}``                      Transform3D: camera pose ``T_world_camera``
``world/cameras/{cam}/image``                Pinhole: ``K``, resolution, OpenCV axes (RDF)
``world/cameras/{cam}/image/color``          Image (H, W, 3) RGB
``world/cameras/{cam}/image/depth``          DepthImage (H, W), metres via ``meter``
``world/fields/{channel}``                   Points3D (K, 3), viridis colours of that channel
``world/chunk/{arm}/trajectory``             LineStrips3D: one strip (H, 3) per chunk
``world/chunk/{arm}/executed``               Points3D (1, 3): the chunk's first action
``world/robot/{arm}/ee``                     Points3D (1, 3): end effector from proprio
``world/actions/{arm}``                      Points3D (1, 3): a recorded executed action
``world/episode/actions/{arm}``              LineStrips3D (T, 3), static: a whole episode
``action/executed``                          Scalars (D,): first chunk action / recorded
``robot/joint_pos``                          Scalars (J,): proprio joint positions
``latency/{stage}_ms``                       Scalars: ``chunk.timings`` per stage
``latency/frame_to_chunk_ms``                Scalars: chunk arrival - obs capture time
``latency/frame_to_viewer_ms``               Scalars: observation arrival - capture time
``errors``                                   TextLog: server errors
==========================================  ==============================================
"""

from __future__ import annotations

import time

import numpy as np
import rerun as rr
from gendp_protocols.messages import (
    ACTION_SPACES,
    ActionChunk,
    CameraFrame,
    Error,
    FieldsDebug,
    Observation,
)

from gendp_view.blueprint import CAPTURE_TIMELINE, default_blueprint
from gendp_view.colormap import viridis
from gendp_view.trajectory import arm_names, chunk_ee_positions, ee_positions, n_arms_of

SEQ_TIMELINE = "seq"

_ARM_COLORS = [(230, 90, 40), (40, 140, 230), (120, 200, 60), (200, 60, 200)]


def _part(name: str) -> str:
    return rr.escape_entity_path_part(name)


class ViewLogger:
    """Logs GenDP messages to one rerun recording. Not thread-safe: use one thread.

    ``jpeg_quality``: compress colour images before they go to the sink (for a viewer
    across a slow network or a smaller ``.rrd``); None keeps raw pixels.
    """

    def __init__(self, rec: rr.RecordingStream, jpeg_quality: int | None = None) -> None:
        self.rec = rec
        self.jpeg_quality = jpeg_quality
        self.T_world_base: np.ndarray | None = None
        self._capture_time_of_seq: dict[int, int] = {}
        self._cameras: list[str] = []
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    def set_time(self, capture_time_ns: int, seq: int | None = None) -> None:
        """Set the timelines for what is logged next (``seq`` None leaves it unset)."""
        self.rec.reset_time()
        self.rec.set_time(CAPTURE_TIMELINE, timestamp=np.datetime64(int(capture_time_ns), "ns"))
        if seq is not None:
            self.rec.set_time(SEQ_TIMELINE, sequence=int(seq))

    # Observations -------------------------------------------------------------------

    def log_observation(self, obs: Observation, received_time_ns: int | None = None) -> None:
        """Cameras (pose, pinhole, colour, depth), proprio and transit latency."""
        self._capture_time_of_seq[obs.seq] = obs.capture_time_ns
        if len(self._capture_time_of_seq) > 1024:
            self._capture_time_of_seq.pop(next(iter(self._capture_time_of_seq)))
        cameras = [c.name for c in obs.cameras]
        if cameras != self._cameras:  # lay out one 2D view per camera
            self._cameras = cameras
            self.rec.send_blueprint(default_blueprint(cameras))
        self.set_time(obs.capture_time_ns, obs.seq)
        for cam in obs.cameras:
            self.log_camera(cam)
        self.log_proprio(obs)
        if received_time_ns is not None:
            self.rec.log(
                "latency/frame_to_viewer_ms",
                rr.Scalars((received_time_ns - obs.capture_time_ns) / 1e6),
            )

    def log_camera(self, cam: CameraFrame) -> None:
        base = f"world/cameras/{_part(cam.name)}"
        T = np.asarray(cam.T_world_camera, dtype=np.float64)
        self.rec.log(base, rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        h, w = cam.image_size
        self.rec.log(
            f"{base}/image",
            rr.Pinhole(
                image_from_camera=np.asarray(cam.K, dtype=np.float32),
                resolution=[w, h],
                camera_xyz=rr.ViewCoordinates.RDF,
                image_plane_distance=0.1,
            ),
        )
        color = rr.Image(cam.color)
        if self.jpeg_quality is not None:
            color = color.compress(jpeg_quality=self.jpeg_quality)
        self.rec.log(f"{base}/image/color", color)
        meter = 1000.0 if cam.depth.dtype == np.uint16 else 1.0
        self.rec.log(
            f"{base}/image/depth", rr.DepthImage(cam.depth, meter=meter, point_fill_ratio=0.2)
        )

    def log_proprio_base(self, obs: Observation) -> None:
        """Remember the arm base poses (for joint-space trajectories) without logging."""
        if obs.proprio.T_world_base is not None:
            self.T_world_base = np.asarray(obs.proprio.T_world_base, dtype=np.float64)

    def log_proprio(self, obs: Observation) -> None:
        p = obs.proprio
        self.log_proprio_base(obs)
        self.rec.log("robot/joint_pos", rr.Scalars(np.asarray(p.joint_pos, dtype=np.float64)))
        ee = self._proprio_ee_positions(obs)
        if ee is None:
            return
        for a, name in enumerate(arm_names(len(ee))):
            self.rec.log(
                f"world/robot/{name}/ee",
                rr.Points3D(ee[a : a + 1], colors=[_ARM_COLORS[a % 4]], radii=0.012),
            )

    def _proprio_ee_positions(self, obs: Observation) -> np.ndarray | None:
        """(A, 3) end effectors in the world: ``ee_pose`` if sent, else FK of ALOHA joints."""
        p = obs.proprio
        if p.ee_pose is not None:
            return np.asarray(p.ee_pose[:, :3, 3], dtype=np.float32)
        per_arm = ACTION_SPACES["joint_pos"]
        if p.joint_pos.shape[0] % per_arm or p.joint_pos.shape[0] == 0:
            return None
        n_arms = p.joint_pos.shape[0] // per_arm
        if self.T_world_base is not None and self.T_world_base.shape[0] != n_arms:
            return None
        try:
            return ee_positions(p.joint_pos[None, :], "joint_pos", self.T_world_base)[:, 0]
        except ImportError:  # robot description not installed: skip the 3D marker
            return None

    # Chunks ------------------------------------------------------------------------

    def log_chunk(self, chunk: ActionChunk, received_time_ns: int | None = None) -> None:
        """Predicted trajectory per arm, the first (executed) action, stage latencies."""
        self._capture_time_of_seq.setdefault(chunk.obs_seq, chunk.obs_capture_time_ns)
        self.set_time(chunk.obs_capture_time_ns, chunk.obs_seq)
        xyz = chunk_ee_positions(chunk, self._base_poses_for(chunk.action_space, chunk.actions))
        for a, name in enumerate(arm_names(len(xyz))):  # xyz: (A, H, 3)
            color = _ARM_COLORS[a % 4]
            self.rec.log(
                f"world/chunk/{name}/trajectory",
                rr.LineStrips3D([xyz[a]], colors=[color], radii=0.004),
            )
            self.rec.log(
                f"world/chunk/{name}/executed",
                rr.Points3D(xyz[a, :1], colors=[color], radii=0.01),
            )
        self.rec.log("action/executed", rr.Scalars(chunk.actions[0].astype(np.float64)))
        for stage, ms in chunk.timings.items():
            self.rec.log(f"latency/{_part(stage)}_ms", rr.Scalars(float(ms)))
        if received_time_ns is not None:
            self.rec.log(
                "latency/frame_to_chunk_ms",
                rr.Scalars((received_time_ns - chunk.obs_capture_time_ns) / 1e6),
            )

    def log_action(
        self, action: np.ndarray, action_space: str | None, capture_time_ns: int, seq: int | None
    ) -> None:
        """An action that was executed (recorded episodes, rollouts): scalars and 3D marker."""
        self.set_time(capture_time_ns, seq)
        action = np.asarray(action, dtype=np.float64)
        self.rec.log("action/executed", rr.Scalars(action))
        if action_space is None:
            return
        xyz = ee_positions(
            action[None, :], action_space, self._base_poses_for(action_space, action)
        )
        for a, name in enumerate(arm_names(len(xyz))):
            self.rec.log(
                f"world/actions/{name}",
                rr.Points3D(xyz[a], colors=[_ARM_COLORS[a % 4]], radii=0.01),
            )

    def log_trajectory(self, entity: str, actions: np.ndarray, action_space: str) -> None:
        """A whole action sequence (H, D) as one static line strip per arm under ``entity``."""
        xyz = ee_positions(actions, action_space, self._base_poses_for(action_space, actions[0]))
        for a, name in enumerate(arm_names(len(xyz))):
            self.rec.log(
                f"{entity}/{name}",
                rr.LineStrips3D([xyz[a]], colors=[_ARM_COLORS[a % 4]], radii=0.002),
                static=True,
            )

    def _base_poses_for(self, action_space: str, action: np.ndarray) -> np.ndarray | None:
        n_arms = n_arms_of(action_space, action.shape[-1])
        if self.T_world_base is not None and self.T_world_base.shape[0] == n_arms:
            return self.T_world_base
        return None

    # Fields ------------------------------------------------------------------------

    def log_fields(self, fields: FieldsDebug) -> None:
        """One point cloud entity per semantic channel, coloured by that channel."""
        self.set_time(fields.capture_time_ns, fields.obs_seq)
        n_channels = fields.semantic.shape[1]
        if fields.semantic.shape[0] != fields.points.shape[0]:
            raise ValueError(
                f"semantic: {fields.semantic.shape[0]} rows for {fields.points.shape[0]} points"
            )
        names = list(fields.channels) if len(fields.channels) == n_channels else []
        names = names or [f"channel{m}" for m in range(n_channels)]
        for m, name in enumerate(names):
            self.rec.log(
                f"world/fields/{_part(name)}",
                rr.Points3D(fields.points, colors=viridis(fields.semantic[:, m]), radii=0.003),
            )

    # Errors ------------------------------------------------------------------------

    def capture_time_of(self, seq: int | None) -> int | None:
        """Capture time of observation ``seq`` if an observation or chunk named it."""
        return None if seq is None else self._capture_time_of_seq.get(seq)

    def log_error(self, error: Error, received_time_ns: int | None = None) -> None:
        """A text event at the capture time of the observation it names (else arrival)."""
        t = self._capture_time_of_seq.get(error.seq) if error.seq is not None else None
        if t is None:
            t = received_time_ns if received_time_ns is not None else time.time_ns()
        self.set_time(t, error.seq)
        where = f" {error.field}:" if error.field else ""
        server = f" (server {error.server_id})" if error.server_id else ""
        self.rec.log(
            "errors",
            rr.TextLog(
                f"[{error.code}]{where} {error.message}{server}", level=rr.TextLogLevel.ERROR
            ),
        )

    def log_viewer_warning(self, text: str) -> None:
        """Problems of the viewer itself (undecodable payloads), at arrival time."""
        self.set_time(time.time_ns())
        self.rec.log("viewer/warnings", rr.TextLog(text, level=rr.TextLogLevel.WARN))
