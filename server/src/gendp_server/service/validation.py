"""Checks an observation against what the loaded pipeline expects.

The codec already checks types, dtypes, shapes and finite poses; this adds what only
the server knows: the camera set, the image size, depth values, the robot's identity and
the observation's age. Every failure is a :class:`ProtocolError` naming the field.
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
from gendp_protocols.messages import Observation
from gendp_server.service.pipeline import PipelineSpec


def check_observation(
    obs: Observation,
    spec: PipelineSpec,
    key_robot_id: str,
    allowed_robots: set[str] | None = None,
    max_age_s: float | None = None,
    allow_nan_depth: bool = False,
    now_ns: int | None = None,
) -> None:
    """Raise :class:`ProtocolError` if ``obs`` cannot be served.

    ``key_robot_id`` is the robot id of the key the observation arrived on.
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
    if max_age_s is not None:
        now_ns = time.time_ns() if now_ns is None else now_ns
        age_s = (now_ns - obs.capture_time_ns) * 1e-9
        if age_s > max_age_s:
            raise ProtocolError(
                "capture_time_ns",
                f"observation is {age_s:.3f} s old, more than max_obs_age_s={max_age_s}",
                STALE,
            )
