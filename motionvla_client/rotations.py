"""Euler (roll, pitch, yaw) deltas -> axis-angle, the conversion SimplerEnv's WidowX controller needs.

Why our own: Bridge actions are roll/pitch/yaw deltas, the SimplerEnv action is an axis-angle vector, and the
official clients use ``transforms3d.euler.euler2axangle(roll, pitch, yaw)`` (static 'sxyz' axes:
R = Rz(yaw) Ry(pitch) Rx(roll)), a dependency the eval environment may lack. This is the same map in numpy, with
transforms3d's conventions: the angle is ``2 acos(w)`` of the unnormalized-sign quaternion (in [0, 2π)), and the
identity gives axis (1, 0, 0) with angle 0. Tests check it against an independent rotation-matrix construction.
"""

from __future__ import annotations

import math

import numpy as np

_IDENTITY_EPS = 1e-12  # below this squared vector norm the rotation is the identity (axis undefined)


def euler_to_quaternion(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """(w, x, y, z) of R = Rz(yaw) @ Ry(pitch) @ Rx(roll)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return np.array([cr * cp * cy + sr * sp * sy,
                     sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy,
                     cr * cp * sy - sr * sp * cy])


def quaternion_to_axis_angle(q: np.ndarray) -> tuple[np.ndarray, float]:
    """(unit axis, angle) of a unit quaternion (w, x, y, z); angle = 2 acos(w)."""
    w, x, y, z = (float(v) for v in q)
    norm2 = x * x + y * y + z * z
    if norm2 < _IDENTITY_EPS:
        return np.array([1.0, 0.0, 0.0]), 0.0
    return np.array([x, y, z]) / math.sqrt(norm2), 2.0 * math.acos(max(-1.0, min(1.0, w)))


def quat_xyzw_to_axis_angle(quat: np.ndarray) -> np.ndarray:
    """robosuite's ``quat2axisangle``: (x, y, z, w) -> axis * angle [3] with angle = 2 acos(w) in [0, 2π) and
    zeros for the identity; the map LIBERO's RLDS ``observation/state`` was recorded with (EEF orientation)."""
    x, y, z, w = (float(v) for v in np.asarray(quat, dtype=np.float64).reshape(4))
    w = max(-1.0, min(1.0, w))
    den = math.sqrt(1.0 - w * w)
    if math.isclose(den, 0.0):
        return np.zeros(3)
    return np.array([x, y, z]) * 2.0 * math.acos(w) / den


def euler_to_axis_angle(rpy: np.ndarray) -> np.ndarray:
    """roll/pitch/yaw delta [3] -> axis * angle [3] (float64)."""
    roll, pitch, yaw = (float(v) for v in np.asarray(rpy, dtype=np.float64).reshape(3))
    axis, angle = quaternion_to_axis_angle(euler_to_quaternion(roll, pitch, yaw))
    return axis * angle
