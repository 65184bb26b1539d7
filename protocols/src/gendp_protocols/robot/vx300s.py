"""ViperX 300s (ALOHA puppet arm) kinematics and point model, numpy only.

Read from the ``gym-aloha`` MJCF ``vx300s_left.xml`` (Apache-2.0): every body offset
is a pure translation (no body rotations), the joint axes are z, y, y, x, y, x. The
arm base frame is the MJCF body ``vx300s_left`` (bottom of the base plate, x forward,
z up); at q = 0 the arm points along +x.

End effector ("ee", the gripper centre): the ``gripper_link`` frame moved
``EE_OFFSET_M`` along its x axis to the middle of the finger pads of ALOHA's custom
fingers; x points out of the gripper, y is the finger opening direction, z is the
top of the gripper.

Gripper: ALOHA's puppet gripper joint (radians, ``GRIPPER_OPEN_RAD`` ..
``GRIPPER_CLOSED_RAD``) maps linearly to the normalized opening (1 open, 0 closed),
which maps linearly to the finger slide joint position (``FINGER_OPEN_M`` ..
``FINGER_CLOSED_M``, per finger, distance of the finger link from the centre plane;
the MJCF limits it to ``FINGER_JOINT_LIMITS``).

ALOHA 14-D joint layout: per arm the 6 joints of ``JOINT_NAMES`` then the normalized
gripper; left arm first.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

JOINT_NAMES: tuple[str, ...] = (
    "waist",
    "shoulder",
    "elbow",
    "forearm_roll",
    "wrist_angle",
    "wrist_rotate",
)
JOINT_LIMITS = np.array(
    [
        [-3.14158, 3.14158],
        [-1.85005, 1.25664],
        [-1.76278, 1.6057],
        [-3.14158, 3.14158],
        [-1.8675, 2.23402],
        [-3.14158, 3.14158],
    ]
)
"""(6, 2) radians, from the MJCF joint ranges."""

JOINT_OFFSETS = np.array(
    [
        [0.0, 0.0, 0.079],  # base -> shoulder_link (waist)
        [0.0, 0.0, 0.04805],  # shoulder_link -> upper_arm_link (shoulder)
        [0.05955, 0.0, 0.3],  # upper_arm_link -> upper_forearm_link (elbow)
        [0.2, 0.0, 0.0],  # upper_forearm_link -> lower_forearm_link (forearm_roll)
        [0.1, 0.0, 0.0],  # lower_forearm_link -> wrist_link (wrist_angle)
        [0.069744, 0.0, 0.0],  # wrist_link -> gripper_link (wrist_rotate)
    ]
)
"""(6, 3) m: translation from the parent link to the child link where joint i sits."""

JOINT_AXES = np.array(
    [[0, 0, 1], [0, 1, 0], [0, 1, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0]], dtype=np.float64
)
"""(6, 3): joint axes in the child link frame."""

LINK_NAMES: tuple[str, ...] = (
    "base_link",
    "shoulder_link",
    "upper_arm_link",
    "upper_forearm_link",
    "lower_forearm_link",
    "wrist_link",
    "gripper_link",
    "ee",
)
FINGER_LINK_OFFSET_M = 0.0687
"""Finger links sit this far along gripper_link x (MJCF ``left_finger_link`` pos)."""
FINGER_PAD_INNER_M = 0.0224
"""Inner pad face of a finger is this far inward of its link (custom ALOHA finger mesh)."""
EE_OFFSET_M = 0.13
"""gripper_link -> ee along x: the middle of the finger pads (links at 0.0687 + pads 0.045..0.085)."""

GRIPPER_OPEN_RAD = 1.4910
GRIPPER_CLOSED_RAD = -0.6213
FINGER_OPEN_M = 0.058
FINGER_CLOSED_M = 0.01844
FINGER_JOINT_LIMITS = (0.021, 0.057)
"""Per-finger slide range in the MJCF (the left finger; the right one mirrors it)."""


def normalize_gripper(rad: np.ndarray | float) -> np.ndarray | float:
    """Puppet gripper joint (rad) -> opening, 0 closed .. 1 open (not clipped)."""
    return (np.asarray(rad) - GRIPPER_CLOSED_RAD) / (GRIPPER_OPEN_RAD - GRIPPER_CLOSED_RAD)


def unnormalize_gripper(x: np.ndarray | float) -> np.ndarray | float:
    """Opening (0 closed .. 1 open) -> puppet gripper joint (rad)."""
    return np.asarray(x) * (GRIPPER_OPEN_RAD - GRIPPER_CLOSED_RAD) + GRIPPER_CLOSED_RAD


def finger_position(x: np.ndarray | float) -> np.ndarray | float:
    """Opening (0..1) -> per-finger slide position (m) of the left finger (right = minus)."""
    return FINGER_CLOSED_M + np.asarray(x) * (FINGER_OPEN_M - FINGER_CLOSED_M)


def finger_gap(x: np.ndarray | float) -> np.ndarray | float:
    """Opening (0..1) -> distance (m) between the two finger pads (>= 0)."""
    q = np.clip(finger_position(x), *FINGER_JOINT_LIMITS)
    return np.maximum(2.0 * (q - FINGER_PAD_INNER_M), 0.0)


def _rot(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotations (..., 3, 3) about a fixed unit axis (3,) by angles (...)."""
    c, s = np.cos(angle)[..., None, None], np.sin(angle)[..., None, None]
    k = np.array(
        [[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]], dtype=np.float64
    )
    return np.eye(3) + s * k + (1 - c) * (k @ k)


def _chain(q: np.ndarray) -> list[np.ndarray]:
    """Link frames [(..., 4, 4)] for LINK_NAMES (base .. ee), q (..., 6)."""
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1] != 6:
        raise ValueError(f"q: expected (..., 6) joint positions, got shape {q.shape}")
    batch = q.shape[:-1]
    T = np.broadcast_to(np.eye(4), batch + (4, 4)).copy()
    frames = [T.copy()]
    for i in range(6):
        step = np.broadcast_to(np.eye(4), batch + (4, 4)).copy()
        step[..., :3, :3] = _rot(JOINT_AXES[i], q[..., i])
        step[..., :3, 3] = JOINT_OFFSETS[i]
        T = T @ step
        frames.append(T)
    ee = np.eye(4)
    ee[0, 3] = EE_OFFSET_M
    frames.append(T @ ee)
    return frames


def forward_kinematics(q: np.ndarray) -> np.ndarray:
    """End-effector pose (..., 4, 4) in the arm base frame for q (..., 6)."""
    return _chain(q)[-1]


def link_frames(q: np.ndarray) -> np.ndarray:
    """Every link frame of LINK_NAMES (L=8, 4, 4) in the base frame for q (6,)."""
    return np.stack(_chain(np.asarray(q, dtype=np.float64).reshape(6)))


def jacobian(q: np.ndarray) -> np.ndarray:
    """Geometric Jacobian (6, 6) of the ee in the base frame: rows vx vy vz wx wy wz."""
    frames = _chain(np.asarray(q, dtype=np.float64).reshape(6))
    p_ee = frames[-1][:3, 3]
    J = np.zeros((6, 6))
    for i in range(6):
        T = frames[i + 1]  # joint i sits at the origin of child link i+1
        axis = T[:3, :3] @ JOINT_AXES[i]
        J[:3, i] = np.cross(axis, p_ee - T[:3, 3])
        J[3:, i] = axis
    return J


def _rotation_error(R_target: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Axis-angle vector (3,) of R_target @ R.T (base frame)."""
    E = R_target @ R.T
    cos = np.clip((np.trace(E) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    v = np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]])
    if angle < 1e-6:
        return 0.5 * v
    if np.pi - angle < 1e-4:  # near pi: axis from the symmetric part
        axis = np.sqrt(np.maximum((np.diag(E) + 1.0) / 2.0, 0.0))
        axis *= np.sign(v + (v == 0)) if np.abs(v).sum() > 1e-9 else 1.0
        return angle * axis / max(np.linalg.norm(axis), 1e-9)
    return angle * v / (2.0 * np.sin(angle))


WRIST_TO_EE_M = JOINT_OFFSETS[5, 0] + EE_OFFSET_M
"""The three wrist axes meet at the wrist_link origin (a spherical wrist), this far behind the ee."""


def _wrap_candidates(angle: float, lo: float, hi: float) -> list[float]:
    return [a for a in (angle - 2 * np.pi, angle, angle + 2 * np.pi) if lo - 1e-9 <= a <= hi + 1e-9]


def analytic_ik_candidates(T_base_ee: np.ndarray) -> list[np.ndarray]:
    """Closed-form solutions (each (6,)) within JOINT_LIMITS, from the spherical wrist.

    Waist from the wrist centre's azimuth (and its flip), shoulder and elbow from the
    planar two-link problem (elbow up/down), wrist from an X-Y-X Euler decomposition
    (both signs). Empty when the pose is out of reach.
    """
    T = np.asarray(T_base_ee, dtype=np.float64)
    p_w = T[:3, 3] - T[:3, 0] * WRIST_TO_EE_M
    a = np.array([JOINT_OFFSETS[2, 0], JOINT_OFFSETS[2, 2]])  # upper arm (x, z)
    b_len = JOINT_OFFSETS[3, 0] + JOINT_OFFSETS[4, 0]  # forearm to the wrist centre
    rho = float(np.linalg.norm(a))
    phi = float(np.arctan2(a[1], a[0]))
    z = p_w[2] - JOINT_OFFSETS[0, 2] - JOINT_OFFSETS[1, 2]
    r_xy = float(np.hypot(p_w[0], p_w[1]))
    out: list[np.ndarray] = []
    lim = JOINT_LIMITS
    for q0, r in ((np.arctan2(p_w[1], p_w[0]), r_xy), (np.arctan2(p_w[1], p_w[0]) + np.pi, -r_xy)):
        w = np.array([r, z])
        c = (w @ w - a @ a - b_len**2) / (2 * b_len * rho)
        if abs(c) > 1.0:
            continue
        for sign in (1.0, -1.0):
            q2 = sign * np.arccos(c) - phi
            v = a + b_len * np.array([np.cos(q2), -np.sin(q2)])
            q1 = np.arctan2(v[1], v[0]) - np.arctan2(w[1], w[0])
            q1 = (q1 + np.pi) % (2 * np.pi) - np.pi
            R04 = _rot(JOINT_AXES[0], np.array(q0)) @ _rot(JOINT_AXES[1], np.array(q1 + q2))
            M = R04.T @ T[:3, :3]
            q4 = float(np.arccos(np.clip(M[0, 0], -1.0, 1.0)))
            sb = np.sin(q4)
            if abs(sb) < 1e-6:
                wrist = [(0.0, q4, float(np.arctan2(M[2, 1], M[1, 1])))]
            else:
                q3 = float(np.arctan2(M[1, 0] / sb, -M[2, 0] / sb))
                q5 = float(np.arctan2(M[0, 1] / sb, M[0, 2] / sb))
                wrist = [(q3, q4, q5), (q3 + np.pi, -q4, q5 + np.pi)]
            for q3, q4_, q5 in wrist:
                for j0 in _wrap_candidates(q0, *lim[0]):
                    if not (lim[1, 0] <= q1 <= lim[1, 1] and lim[2, 0] <= q2 <= lim[2, 1]):
                        continue
                    if not lim[4, 0] <= q4_ <= lim[4, 1]:
                        continue
                    for j3 in _wrap_candidates((q3 + np.pi) % (2 * np.pi) - np.pi, *lim[3]):
                        for j5 in _wrap_candidates((q5 + np.pi) % (2 * np.pi) - np.pi, *lim[5]):
                            out.append(np.array([j0, q1, q2, j3, q4_, j5]))
    return out


def _keep_roll_seed(q: np.ndarray, q_init: np.ndarray, T_base_ee: np.ndarray) -> np.ndarray:
    """q with forearm_roll kept at q_init's and the wrist angles re-solved for it (6,)."""
    R04 = _rot(JOINT_AXES[0], np.array(q[0])) @ _rot(JOINT_AXES[1], np.array(q[1] + q[2]))
    N = _rot(JOINT_AXES[3], np.array(-q_init[3])) @ R04.T @ T_base_ee[:3, :3]
    out = q.copy()
    out[3] = q_init[3]
    out[4] = np.arctan2(-N[2, 0], N[0, 0])
    rot = np.arctan2(-N[1, 2], N[1, 1])
    out[5] = min(_wrap_candidates(rot, -4 * np.pi, 4 * np.pi), key=lambda a: abs(a - q_init[5]))
    return np.clip(out, *JOINT_LIMITS.T)


def inverse_kinematics(
    T_base_ee: np.ndarray,
    q_init: np.ndarray,
    *,
    max_iters: int = 200,
    pos_tol: float = 1e-4,
    rot_tol: float = 1e-3,
    damping: float = 0.05,
    max_step: float = 0.3,
    rot_weight: float = 0.3,
    restarts: int = 2,
    seed: int = 0,
) -> tuple[np.ndarray, bool]:
    """Joint positions (6,) reaching the ee pose (4, 4) (base frame), and whether it converged.

    Seeds: the closed-form solution nearest to ``q_init`` (6,) (so a stream of nearby
    targets gives a continuous joint path), then ``q_init`` itself, then ``restarts``
    deterministic random starts near it. From each seed, damped least squares clamped
    to JOINT_LIMITS every step; the first converged result is returned, else the best.
    ``rot_weight`` (m/rad) trades orientation against position error while iterating.
    """
    T_t = np.asarray(T_base_ee, dtype=np.float64)
    if T_t.shape != (4, 4):
        raise ValueError(f"T_base_ee: expected (4, 4), got {T_t.shape}")
    q0 = np.clip(np.asarray(q_init, dtype=np.float64).reshape(6), *JOINT_LIMITS.T)
    rng = np.random.default_rng(seed)
    W = np.diag([1.0, 1.0, 1.0, rot_weight, rot_weight, rot_weight])
    seeds = []
    candidates = analytic_ik_candidates(T_t)
    if candidates:
        nearest = min(candidates, key=lambda c: float(np.abs(c - q0).sum()))
        if np.abs(nearest - q0).max() > 0.5:
            # near the wrist singularity roll and rotate trade off: keep the roll instead
            seeds.append(_keep_roll_seed(nearest, q0, T_t))
        seeds.append(nearest)
    seeds.append(q0)
    seeds += [np.clip(q0 + rng.normal(0, 0.6, 6), *JOINT_LIMITS.T) for _ in range(restarts)]
    best_q, best_cost = q0, np.inf
    for q in seeds:
        for _ in range(max_iters):
            T = forward_kinematics(q)
            e_pos = T_t[:3, 3] - T[:3, 3]
            e_rot = _rotation_error(T_t[:3, :3], T[:3, :3])
            pe, re = np.linalg.norm(e_pos), np.linalg.norm(e_rot)
            cost = pe + rot_weight * re
            if cost < best_cost:
                best_q, best_cost = q.copy(), cost
            if pe < pos_tol and re < rot_tol:
                return q, True
            J = W @ jacobian(q)
            e = W @ np.concatenate([e_pos, e_rot])
            dq = J.T @ np.linalg.solve(J @ J.T + damping**2 * np.eye(6), e)
            norm = np.linalg.norm(dq)
            if norm > max_step:
                dq *= max_step / norm
            q = np.clip(q + dq, *JOINT_LIMITS.T)
    return best_q, False


# ---------------------------------------------------------------- point model


@dataclass(frozen=True)
class MeshGeom:
    """A visual mesh of a link: STL file (mm) and its pose (4, 4) in the link frame."""

    file: str
    pose: np.ndarray


def _pose(pos: tuple[float, float, float], R: np.ndarray | None = None) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = pos
    if R is not None:
        T[:3, :3] = R
    return T


_RZ90 = _rot(np.array([0.0, 0.0, 1.0]), np.array(np.pi / 2))  # MJCF quat 0.707107 0 0 0.707107
_RX180 = _rot(np.array([1.0, 0.0, 0.0]), np.array(np.pi))  # MJCF quat 0 1 0 0
# MJCF euler="3.14 1.57 0" (intrinsic xyz) of the finger geoms.
_R_FINGER = _rot(np.array([1.0, 0.0, 0.0]), np.array(3.14)) @ _rot(
    np.array([0.0, 1.0, 0.0]), np.array(1.57)
)

LINK_MESHES: dict[str, tuple[MeshGeom, ...]] = {
    "base_link": (MeshGeom("vx300s_1_base.stl", _pose((0, 0, 0), _RZ90)),),
    "shoulder_link": (MeshGeom("vx300s_2_shoulder.stl", _pose((0, 0, -0.003), _RZ90)),),
    "upper_arm_link": (MeshGeom("vx300s_3_upper_arm.stl", _pose((0, 0, 0), _RZ90)),),
    "upper_forearm_link": (MeshGeom("vx300s_4_upper_forearm.stl", _pose((0, 0, 0))),),
    "lower_forearm_link": (MeshGeom("vx300s_5_lower_forearm.stl", _pose((0, 0, 0), _RX180)),),
    "wrist_link": (MeshGeom("vx300s_6_wrist.stl", _pose((0, 0, 0), _RZ90)),),
    "gripper_link": (
        MeshGeom("vx300s_7_gripper.stl", _pose((-0.02, 0, 0), _RZ90)),
        MeshGeom("vx300s_9_gripper_bar.stl", _pose((-0.020175, 0, 0), _RZ90)),
        # gripper_prop_link (fixed, at x = 0.0485) with its geom at x = -0.0685
        MeshGeom("vx300s_8_gripper_prop.stl", _pose((0.0485 - 0.0685, 0, 0), _RZ90)),
    ),
    "left_finger_link": (
        MeshGeom("vx300s_10_custom_finger_left.stl", _pose((0.005, -0.052, 0), _R_FINGER)),
    ),
    "right_finger_link": (
        MeshGeom("vx300s_10_custom_finger_right.stl", _pose((0.005, 0.052, 0), _R_FINGER)),
    ),
}
"""Visual meshes per link, poses read from the MJCF geoms."""


@lru_cache(maxsize=1)
def _link_points() -> dict[str, np.ndarray]:
    from gendp_protocols.robot.mesh_points import POINTS_FILE

    with np.load(POINTS_FILE) as data:
        return {k: data[k].astype(np.float64) for k in data.files}


def finger_link_frames(T_gripper: np.ndarray, opening: float) -> tuple[np.ndarray, np.ndarray]:
    """Left and right finger link frames (4, 4) for a gripper_link frame (4, 4) and opening."""
    qf = float(np.clip(finger_position(opening), *FINGER_JOINT_LIMITS))
    left = T_gripper @ _pose((FINGER_LINK_OFFSET_M, qf, 0.0))
    right = T_gripper @ _pose((FINGER_LINK_OFFSET_M, -qf, 0.0))
    return left, right


def _transform(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    return points @ T[:3, :3].T + T[:3, 3]


def _subsample(points: np.ndarray, n: int | None) -> np.ndarray:
    if n is None or n >= len(points):
        return points
    idx = np.linspace(0, len(points) - 1, n).round().astype(int)
    return points[idx]


def robot_surface_points(
    q: np.ndarray,
    T_world_base: np.ndarray,
    gripper: float = 1.0,
    points_per_link: int | None = None,
) -> np.ndarray:
    """Points (P, 3) on every link's surface (world frame) for q (6,) and gripper opening.

    For removing the arm from a point cloud; ``points_per_link`` (default all, 1500)
    thins them. Points come from the shipped mesh samples (``vx300s_points.npz``).
    """
    pts = _link_points()
    frames = link_frames(q)
    T_wb = np.asarray(T_world_base, dtype=np.float64)
    out = []
    for name, T in zip(LINK_NAMES[:-1], frames[:-1]):
        out.append(_transform(_subsample(pts[name], points_per_link), T_wb @ T))
    left, right = finger_link_frames(frames[LINK_NAMES.index("gripper_link")], gripper)
    out.append(_transform(_subsample(pts["left_finger_link"], points_per_link), T_wb @ left))
    out.append(_transform(_subsample(pts["right_finger_link"], points_per_link), T_wb @ right))
    return np.concatenate(out)


def gripper_points(T_world_ee: np.ndarray, opening: float, n: int = 512) -> np.ndarray:
    """n points (n, 3) on the gripper (palm, bar, both fingers) at an ee pose and opening.

    Half the points are on the fingers, half on the palm, so the fingers stay visible.
    """
    pts = _link_points()
    T_ee = np.asarray(T_world_ee, dtype=np.float64)
    T_grip = T_ee @ _pose((-EE_OFFSET_M, 0.0, 0.0))
    left, right = finger_link_frames(T_grip, opening)
    n_finger = n // 4
    n_palm = n - 2 * n_finger
    return np.concatenate(
        [
            _transform(_subsample(pts["gripper_link"], n_palm), T_grip),
            _transform(_subsample(pts["left_finger_link"], n_finger), left),
            _transform(_subsample(pts["right_finger_link"], n_finger), right),
        ]
    )
