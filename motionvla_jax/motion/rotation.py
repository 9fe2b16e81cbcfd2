"""Base-frame rotation steps of an end-effector orientation path given as extrinsic-xyz euler angles.

Differencing euler angles gives the base-frame roll/pitch/yaw rates only while pitch and yaw stay near zero: once
the hand has turned 45 degrees in yaw, a pure base-frame roll shows up as much in the "pitch" difference as in the
"roll" one. The rotation vector of R[t+1] R[t]^T is the base-frame rotation of each step whatever the pose, the
same quantity as an operational-space controller's rotation command (axis-angle deltas in the base frame).
"""

from __future__ import annotations

import numpy as np


def euler_xyz_matrices(euler: np.ndarray) -> np.ndarray:
    """[N, 3, 3] rotation matrices R = Rz(yaw) Ry(pitch) Rx(roll) of extrinsic-xyz euler angles [N, 3] (radians)."""
    r, p, y = (np.asarray(euler, np.float64)[:, i] for i in range(3))
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.stack([
        np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
        np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
        np.stack([-sp, cp * sr, cp * cr], -1)], 1)


def rotation_steps(euler: np.ndarray) -> np.ndarray:
    """[N - 1, 3] base-frame rotation vectors (radians) of the steps between consecutive orientations."""
    rot = euler_xyz_matrices(euler)
    rel = rot[1:] @ np.transpose(rot[:-1], (0, 2, 1))
    cos = np.clip((np.trace(rel, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    axis = np.stack([rel[:, 2, 1] - rel[:, 1, 2], rel[:, 0, 2] - rel[:, 2, 0], rel[:, 1, 0] - rel[:, 0, 1]], -1)
    sin = np.sin(angle)
    # angle / (2 sin angle) -> 1/2 as the step vanishes; steps near pi (never real at a control rate) keep it too
    scale = np.where(sin > 1e-6, angle / np.where(sin > 1e-6, 2.0 * sin, 1.0), 0.5)
    return axis * scale[:, None]
