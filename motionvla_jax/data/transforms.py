"""Pure numpy helpers the per-dataset standardizations are built from: gripper conventions and rotation formats.

Euler angles everywhere in this package are **extrinsic x-y-z** (roll about the fixed x axis, then pitch about
fixed y, then yaw about fixed z; R = Rz(yaw) Ry(pitch) Rx(roll)). That is what OpenVLA's
``tft.euler.from_quaternion`` returns and what ``scipy.spatial.transform.Rotation.as_euler("xyz")`` computes.
Quaternions are scalar-last ``(x, y, z, w)``, as in the OXE datasets that store them.
"""

from __future__ import annotations

import numpy as np


def invert_gripper(gripper: np.ndarray) -> np.ndarray:
    """1 - g: turns "1 = closed" into "1 = open"."""
    return 1.0 - np.asarray(gripper, dtype=np.float32)


def binarize_gripper(gripper: np.ndarray, open_above: float = 0.95, closed_below: float = 0.05) -> np.ndarray:
    """Absolute continuous gripper -> {0, 1}. An in-between value takes the value of the next decided step.

    Scans backwards like OpenVLA's ``binarize_gripper_actions``: the carry starts at the raw last value, so
    in-between values after the last decided step keep that raw value.
    """
    gripper = np.asarray(gripper, dtype=np.float32)
    is_open = gripper > open_above
    decided = is_open | (gripper < closed_below)
    out = np.empty(gripper.shape, dtype=np.float32)
    carry = gripper[-1] if gripper.size else np.float32(0)
    for t in range(gripper.shape[0] - 1, -1, -1):
        if decided[t]:
            carry = np.float32(is_open[t])
        out[t] = carry
    return out


def rel2abs_gripper(gripper: np.ndarray, deadband: float = 0.1) -> np.ndarray:
    """Relative gripper command (+1 close, -1 open, |g| <= deadband no change) -> absolute {0 = closed, 1 = open}.

    Before the first command the gripper is assumed to be in the opposite state of that command (open when the
    episode has no command at all), as in OpenVLA's ``rel2abs_gripper_actions``.
    """
    gripper = np.asarray(gripper, dtype=np.float32)
    command = np.where(gripper < -deadband, 1, np.where(gripper > deadband, -1, 0))  # +1 = open, -1 = close
    nonzero = np.flatnonzero(command)
    carry = -int(command[nonzero[0]]) if nonzero.size else 1
    out = np.empty(gripper.shape, dtype=np.float32)
    for t in range(gripper.shape[0]):
        if command[t] != 0:
            carry = int(command[t])
        out[t] = carry / 2 + 0.5
    return out


def euler_from_quaternion(quaternion: np.ndarray) -> np.ndarray:
    """(x, y, z, w) quaternions [..., 4] -> extrinsic xyz euler angles [..., 3] (roll, pitch, yaw). Normalizes first."""
    q = np.asarray(quaternion, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1).astype(np.float32)


def quaternion_from_euler(euler: np.ndarray) -> np.ndarray:
    """Extrinsic xyz euler angles [..., 3] -> (x, y, z, w) unit quaternions [..., 4]."""
    e = np.asarray(euler, dtype=np.float64) / 2
    cr, sr = np.cos(e[..., 0]), np.sin(e[..., 0])
    cp, sp = np.cos(e[..., 1]), np.sin(e[..., 1])
    cy, sy = np.cos(e[..., 2]), np.sin(e[..., 2])
    x = sr * cp * cy - cr * sp * sy
    y = cr * sp * cy + sr * cp * sy
    z = cr * cp * sy - sr * sp * cy
    w = cr * cp * cy + sr * sp * sy
    return np.stack([x, y, z, w], axis=-1).astype(np.float32)


def quaternion_from_axis_angle(axis_angle: np.ndarray) -> np.ndarray:
    """Rotation vectors [..., 3] (axis * angle, radians) -> (x, y, z, w) quaternions [..., 4]."""
    v = np.asarray(axis_angle, dtype=np.float64)
    angle = np.linalg.norm(v, axis=-1, keepdims=True)
    # sin(a/2)/a -> 1/2 as a -> 0; the series keeps tiny rotations exact instead of dividing by ~0.
    small = angle < 1e-8
    scale = np.where(small, 0.5 - angle**2 / 48, np.sin(angle / 2) / np.where(small, 1.0, angle))
    return np.concatenate([v * scale, np.cos(angle / 2)], axis=-1)


def euler_from_axis_angle(axis_angle: np.ndarray) -> np.ndarray:
    """Rotation vectors [..., 3] -> extrinsic xyz euler angles [..., 3]. LIBERO stores its EEF orientation this way."""
    return euler_from_quaternion(quaternion_from_axis_angle(axis_angle))


def axis_angle_from_euler(euler: np.ndarray) -> np.ndarray:
    """Extrinsic xyz euler angles [..., 3] -> rotation vectors [..., 3] (used to write LIBERO-like fixtures)."""
    q = quaternion_from_euler(euler).astype(np.float64)
    q = np.where(q[..., 3:4] < 0, -q, q)  # w >= 0 gives the shortest rotation, angle in [0, pi]
    sin_half = np.linalg.norm(q[..., :3], axis=-1, keepdims=True)
    angle = 2 * np.arctan2(sin_half, q[..., 3:4])
    scale = np.where(sin_half < 1e-12, 2.0, angle / np.where(sin_half < 1e-12, 1.0, sin_half))
    return (q[..., :3] * scale).astype(np.float32)


def euler_from_matrix(rotation: np.ndarray) -> np.ndarray:
    """Rotation matrices [..., 3, 3] -> extrinsic xyz euler angles [..., 3]."""
    r = np.asarray(rotation, dtype=np.float64)
    roll = np.arctan2(r[..., 2, 1], r[..., 2, 2])
    pitch = np.arcsin(np.clip(-r[..., 2, 0], -1.0, 1.0))
    yaw = np.arctan2(r[..., 1, 0], r[..., 0, 0])
    return np.stack([roll, pitch, yaw], axis=-1).astype(np.float32)


def matrix_from_euler(euler: np.ndarray) -> np.ndarray:
    """Extrinsic xyz euler angles [..., 3] -> rotation matrices [..., 3, 3]."""
    e = np.asarray(euler, dtype=np.float64)
    cr, sr = np.cos(e[..., 0]), np.sin(e[..., 0])
    cp, sp = np.cos(e[..., 1]), np.sin(e[..., 1])
    cy, sy = np.cos(e[..., 2]), np.sin(e[..., 2])
    rows = [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
    return np.stack([np.stack(row, axis=-1) for row in rows], axis=-2)
