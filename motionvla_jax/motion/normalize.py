"""Per-dimension normalization of actions with the dataset's q01/q99, before any threshold is applied.

The paper applies the Action Tokenizer's normalization first. Its literal form (OpenVLA BOUNDS_Q99) is affine,
2 (x - q01) / (q99 - q01) - 1, which moves zero to -(q99 + q01) / (q99 - q01): on a dataset whose range is
asymmetric a step of zero motion becomes a nonzero "motion" and small moves can flip sign. The default "scale"
mode keeps the same slope, 2 / (q99 - q01), but leaves zero at zero, so only the *size* of a step is rescaled.
Dimensions with q99 == q01 carry no information and become 0 (as OpenVLA does for min == max).

"group" (the default) uses one slope for x, y, z (2 / the widest of their spans) and one for roll, pitch, yaw.
Per-dimension slopes stretch an axis that only carries noise (a rotation the dataset rarely makes, a height that
hardly changes) to the full range, where its noise reads as motion and skews which axes are named; one slope
per group keeps the path's geometry, so "one third of the largest axis" means what it means in metres.
"""

from __future__ import annotations

import numpy as np

from motionvla_jax.motion.config import NormalizationMode
from motionvla_jax.motion.errors import MotionInputError

# Only the six pose deltas are normalized; the gripper is absolute and masked out, as in OpenVLA.
POSE_DIMS = 6


def action_stats(actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """q01 and q99 per dimension of `actions[..., 7]` (all leading axes pooled), as float64."""
    flat = np.asarray(actions, dtype=np.float64).reshape(-1, actions.shape[-1])
    if flat.shape[0] == 0:
        raise MotionInputError("cannot compute statistics of zero steps (field 'actions')")
    q01, q99 = np.quantile(flat, [0.01, 0.99], axis=0)
    return q01, q99


def check_stats(q01, q99, source: str = "stats") -> tuple[np.ndarray, np.ndarray]:
    """q01/q99 as float64 [7] arrays; a clear error when they are missing, short, non-finite or inverted."""
    lo = np.asarray(q01, dtype=np.float64).reshape(-1)
    hi = np.asarray(q99, dtype=np.float64).reshape(-1)
    for name, arr in (("q01", lo), ("q99", hi)):
        if arr.shape[0] < POSE_DIMS:
            raise MotionInputError(f"{source}, field {name!r}: need at least {POSE_DIMS} values, got {arr.shape[0]}")
        bad = np.flatnonzero(~np.isfinite(arr[:POSE_DIMS]))
        if bad.size:
            raise MotionInputError(f"{source}, field {name!r}: value of dimension {bad[0]} is not finite")
    inverted = np.flatnonzero(hi[:POSE_DIMS] < lo[:POSE_DIMS])
    if inverted.size:
        d = inverted[0]
        raise MotionInputError(f"{source}: q99 < q01 in dimension {d} ({hi[d]} < {lo[d]})")
    return lo[:POSE_DIMS], hi[:POSE_DIMS]


def pose_scale(q01: np.ndarray, q99: np.ndarray, mode: NormalizationMode = "scale",
               dtype=np.float64) -> tuple[np.ndarray, np.ndarray]:
    """(slope, offset) [6] of the normalization u = x * slope - offset, computed in float64, cast to `dtype`."""
    lo = np.asarray(q01, dtype=np.float64)[:POSE_DIMS]
    span = np.asarray(q99, dtype=np.float64)[:POSE_DIMS] - lo
    if mode == "group":  # one span for x, y, z and one for roll, pitch, yaw: the widest of the group
        span = np.repeat([span[:3].max(), span[3:].max()], 3)
    live = span > 0
    slope = np.where(live, 2.0 / np.where(live, span, 1.0), 0.0)
    if mode == "affine":
        # Literal map: 2 (x - q01) / span - 1 = x * slope - (2 q01 / span + 1).
        offset = np.where(live, 2.0 * lo / np.where(live, span, 1.0) + 1.0, 0.0)
    elif mode in ("scale", "group"):
        offset = np.zeros(POSE_DIMS)
    else:
        raise ValueError(f"normalization mode must be 'group', 'scale' or 'affine', got {mode!r}")
    return slope.astype(dtype), offset.astype(dtype)


def normalize_pose(pose: np.ndarray, q01: np.ndarray, q99: np.ndarray, mode: NormalizationMode = "scale",
                   clip: float = 1.0, dtype=np.float64) -> np.ndarray:
    """Normalize `pose[..., 6]` (the six deltas) per dimension; the result is clipped to [-clip, clip].

    The arithmetic is done in `dtype`: the pose is cast first, then multiplied and shifted.
    """
    slope, offset = pose_scale(q01, q99, mode, dtype)
    out = np.asarray(pose, dtype=dtype) * slope
    if mode == "affine":
        out -= offset
    np.clip(out, -clip, clip, out=out)
    return out
