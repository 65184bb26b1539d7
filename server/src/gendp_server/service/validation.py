"""Checks an observation against what the loaded pipeline expects.

The codec already checks types, dtypes, shapes and finite poses; this adds what only
the server knows: the camera set, the image size, intrinsics, depth values (and that some
point lands inside the workspace box), proprio sizes for the checkpoint's arms, the robot's
identity and the observation's age (too old, or too far in the future). Every failure is a
:class:`ProtocolError` naming the field.
"""

from __future__ import annotations

import time

import numpy as np
from gendp_protocols.errors import (
    CAMERA_MISMATCH,
    INVALID_FIELD,
    STALE,
    UNKNOWN_ROBOT,
    ProtocolError,
)
from gendp_protocols.messages import ACTION_SPACES, CameraFrame, Observation, Proprio
from gendp_server.service.pipeline import PipelineSpec

_DEPTH_SAMPLES = 80 * 60
"""Depth pixels per camera looked at for the workspace check (a regular subsample)."""


def check_observation(
    obs: Observation,
    spec: PipelineSpec,
    key_robot_id: str,
    allowed_robots: set[str] | None = None,
    max_age_s: float | None = None,
    allow_nan_depth: bool = False,
    now_ns: int | None = None,
    max_future_s: float | None = None,
) -> None:
    """Raise :class:`ProtocolError` if ``obs`` cannot be served.

    ``key_robot_id`` is the robot id of the key the observation arrived on;
    ``max_future_s`` the most a capture time may lie ahead of this host's clock.
    """
    if obs.robot_id != key_robot_id:
        raise ProtocolError(
            "robot_id",
            f"{obs.robot_id!r} does not match the key's robot id {key_robot_id!r}",
            INVALID_FIELD,
        )
    if allowed_robots is not None and obs.robot_id not in allowed_robots:
        raise ProtocolError(
            "robot_id", f"robot {obs.robot_id!r} is not served by this server", UNKNOWN_ROBOT
        )
    names = [c.name for c in obs.cameras]
    if sorted(names) != sorted(spec.cameras):
        missing = sorted(set(spec.cameras) - set(names))
        extra = sorted(set(names) - set(spec.cameras))
        raise ProtocolError(
            "cameras",
            f"expected cameras {list(spec.cameras)}, got {names}"
            + (f" (missing {missing})" if missing else "")
            + (f" (unexpected {extra})" if extra else ""),
            CAMERA_MISMATCH,
        )
    for i, cam in enumerate(obs.cameras):
        if cam.image_size != spec.image_size:
            raise ProtocolError(
                f"cameras[{i}].color",
                f"camera {cam.name!r} image size {cam.image_size} (height, width) is not the "
                f"expected {spec.image_size}",
                CAMERA_MISMATCH,
            )
        if cam.depth.dtype.kind == "f":
            finite = np.isfinite(cam.depth)
            if not finite.all():
                bad = ~finite if not allow_nan_depth else np.isinf(cam.depth)
                if bad.any():
                    kind = "infinite" if np.isinf(cam.depth).any() else "NaN"
                    raise ProtocolError(
                        f"cameras[{i}].depth",
                        f"camera {cam.name!r} depth has {int(bad.sum())} {kind} values",
                        INVALID_FIELD,
                    )
            if (cam.depth < 0).any():
                raise ProtocolError(
                    f"cameras[{i}].depth", f"camera {cam.name!r} depth is negative", INVALID_FIELD
                )
        if not np.isfinite(cam.K).all() or not np.isfinite(cam.T_world_camera).all():
            raise ProtocolError(f"cameras[{i}].T_world_camera", "pose is not finite", INVALID_FIELD)
        _check_intrinsics(cam, f"cameras[{i}].K")
    _check_proprio(obs.proprio, spec)
    _check_prefix(obs, spec)
    _check_depth_in_workspace(obs, spec)
    now_ns = time.time_ns() if now_ns is None else now_ns
    if max_future_s is not None and obs.capture_time_ns > now_ns + max_future_s * 1e9:
        ahead_s = (obs.capture_time_ns - now_ns) * 1e-9
        raise ProtocolError(
            "capture_time_ns",
            f"capture time is {ahead_s:.3g} s ahead of the server's clock, more than "
            f"max_future_skew_s={max_future_s} (is the bridge's clock synchronized?)",
            INVALID_FIELD,
        )
    if max_age_s is not None:
        check_stale(obs.capture_time_ns, max_age_s, now_ns)


MAX_PREFIX_CHUNKS = 4
"""A committed prefix may hold at most this many chunks' worth of actions."""


def _check_prefix(obs: Observation, spec: PipelineSpec) -> None:
    """The committed prefix (protocol 1.2) is in the chunk's action space and bounded."""
    p = obs.committed_prefix
    if p is None:
        return
    n, d = p.actions.shape
    if d != spec.action_dim:
        raise ProtocolError(
            "committed_prefix.actions",
            f"actions have dimension {d}, the policy's {spec.action_space} actions "
            f"{spec.action_dim}",
            INVALID_FIELD,
        )
    if n > MAX_PREFIX_CHUNKS * spec.horizon:
        raise ProtocolError(
            "committed_prefix.actions",
            f"{n} actions, more than {MAX_PREFIX_CHUNKS} chunks of {spec.horizon}",
            INVALID_FIELD,
        )


def check_stale(capture_time_ns: int, max_age_s: float, now_ns: int | None = None) -> None:
    """Raise ``stale`` naming ``capture_time_ns`` when the frame is older than ``max_age_s``."""
    now_ns = time.time_ns() if now_ns is None else now_ns
    age_s = (now_ns - capture_time_ns) * 1e-9
    if age_s > max_age_s:
        raise ProtocolError(
            "capture_time_ns",
            f"observation is {age_s:.3f} s old, more than max_obs_age_s={max_age_s}",
            STALE,
        )


def _check_intrinsics(cam: CameraFrame, path: str) -> None:
    K = cam.K
    h, w = cam.image_size
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if not (fx > 0 and fy > 0):
        raise ProtocolError(
            path, f"focal lengths must be positive, got fx={fx:g}, fy={fy:g}", INVALID_FIELD
        )
    if not (0 <= cx <= w and 0 <= cy <= h):
        raise ProtocolError(
            path,
            f"principal point ({cx:g}, {cy:g}) is outside the {w}x{h} image",
            INVALID_FIELD,
        )
    if not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0:
        raise ProtocolError(path, "last row must be [0, 0, 1] and K[1, 0] zero", INVALID_FIELD)


def _check_proprio(proprio: Proprio, spec: PipelineSpec) -> None:
    arms = spec.n_arms
    if arms is None:
        return
    joints = arms * ACTION_SPACES["joint_pos"]
    if proprio.joint_pos.shape[0] != joints:
        raise ProtocolError(
            "proprio.joint_pos",
            f"{proprio.joint_pos.shape[0]} values; the checkpoint's {arms} arm(s) need {joints} "
            f"({ACTION_SPACES['joint_pos']} per arm: 6 joints + gripper)",
            INVALID_FIELD,
        )
    for name in ("ee_pose", "gripper", "T_world_base"):
        value = getattr(proprio, name)
        if value is not None and value.shape[0] != arms:
            raise ProtocolError(
                f"proprio.{name}",
                f"{value.shape[0]} entries; the checkpoint has {arms} arm(s)",
                INVALID_FIELD,
            )


def _check_depth_in_workspace(obs: Observation, spec: PipelineSpec) -> None:
    """Every camera has some depth, and some camera sees a point inside the workspace box
    (otherwise the fields would have no point to work with)."""
    T_frame_world = np.eye(4)
    if spec.workspace_frame == "base":
        bases = obs.proprio.T_world_base
        if bases is None or bases.shape[0] <= spec.base_arm:
            raise ProtocolError(
                "proprio.T_world_base",
                f"the checkpoint's points are in arm {spec.base_arm}'s base frame; its pose "
                "is missing",
                INVALID_FIELD,
            )
        T_frame_world = np.linalg.inv(bases[spec.base_arm].astype(np.float64))
    inside = 0
    for i, cam in enumerate(obs.cameras):
        h, w = cam.image_size
        step = max(1, int(np.sqrt(h * w / _DEPTH_SAMPLES)))
        depth = cam.depth[::step, ::step]
        z = depth.astype(np.float64) * (1e-3 if depth.dtype == np.uint16 else 1.0)
        valid = np.isfinite(z) & (z > 0)
        if not valid.any():
            raise ProtocolError(
                f"cameras[{i}].depth",
                f"camera {cam.name!r} has no depth measurement (all zero or NaN)",
                INVALID_FIELD,
            )
        if spec.workspace_box is None or inside:
            continue
        v, u = np.nonzero(valid)
        z = z[v, u]
        K = cam.K.astype(np.float64)
        x = (u * step - K[0, 2]) / K[0, 0] * z
        y = (v * step - K[1, 2]) / K[1, 1] * z
        T = T_frame_world @ cam.T_world_camera.astype(np.float64)
        p = np.stack([x, y, z], -1) @ T[:3, :3].T + T[:3, 3]
        lo, hi = np.asarray(spec.workspace_box[0]), np.asarray(spec.workspace_box[1])
        inside += int(np.all((p >= lo) & (p <= hi), axis=1).sum())
    if spec.workspace_box is not None and not inside:
        lo, hi = spec.workspace_box
        raise ProtocolError(
            "cameras[0].depth",
            f"no point of any camera lies inside the workspace box {list(lo)}..{list(hi)} "
            f"({spec.workspace_frame} frame): depth all far, cameras pointing away, or "
            "T_world_camera wrong",
            INVALID_FIELD,
        )
