"""The ECoT-style fixed-threshold baseline (REFERENCE_ALGORITHMS.md §1.3-1.4), vectorized over padded batches.

The action path is integrated into a state path; the window of step t holds the states t .. t+lookahead
(truncated at the episode's end), so the window delta is the sum of actions t .. t+lookahead-1 and the gripper
change is g[min(t+lookahead, L-1)] - g[t]. Raw units, no normalization: that is the baseline's weakness.
"""

from __future__ import annotations

import numpy as np

from motionvla_jax.motion.config import FixedConfig
from motionvla_jax.motion.windows import prefix_sums, window_edge, window_sums


def fixed_codes(actions: np.ndarray, lengths: np.ndarray, config: FixedConfig) -> np.ndarray:
    """int8 [B, T, 6] codes of padded actions [B, T, 7] (already validated); steps past a length get zeros."""
    batch, steps = actions.shape[:2]
    theta = config.threshold
    valid = np.arange(steps)[None, :] < lengths[:, None]
    pose = np.where(valid[..., None], actions[..., :6].astype(np.float64), 0.0)
    delta = window_sums(prefix_sums(pose), config.lookahead, "forward")
    l1 = np.abs(delta[..., 0]) + np.abs(delta[..., 1]) + np.abs(delta[..., 2])
    cap = config.l1_cap * theta
    # Big translations are scaled to an L1 norm of cap: an axis then survives only with > 1/cap of the norm.
    factor = np.where(l1 > cap, cap / np.where(l1 > cap, l1, 1.0), 1.0)
    delta[..., :3] *= factor[..., None]
    delta[..., 3:] /= config.angle_divisor
    sign = (delta > theta).astype(np.int8) - (delta < -theta).astype(np.int8)

    codes = np.zeros((batch, steps, 6), dtype=np.int8)
    codes[..., :3] = sign[..., :3]
    codes[..., 3] = np.where(sign[..., 3] != 0, sign[..., 3], sign[..., 4])  # tilt: roll, else pitch
    codes[..., 4] = sign[..., 5]
    grip = actions[..., 6].astype(np.float64)
    grip = np.where(valid, grip, grip[np.arange(batch), np.maximum(lengths - 1, 0)][:, None])
    change = window_edge(grip, lengths, config.lookahead, "forward") - grip
    g_theta = config.effective_gripper_threshold
    codes[..., 5] = (change > g_theta).astype(np.int8) - (change < -g_theta).astype(np.int8)
    codes[~valid] = 0
    if config.repeat_last:
        repeat_last_code(codes, lengths)
    return codes


def repeat_last_code(codes: np.ndarray, lengths: np.ndarray) -> None:
    """In place: the last real step of each episode of codes [B, T, 6] takes the code of the step before it."""
    rows = np.flatnonzero(lengths >= 2)
    last = lengths[rows].astype(np.int64) - 1
    codes[rows, last] = codes[rows, last - 1]
