"""Action normalization with q01/q99 bounds to [-1, 1] (OpenVLA's BOUNDS_Q99) and its inverse."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np


def _arrays(stats: Mapping) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    try:
        lo, hi = np.asarray(stats["q01"], np.float32), np.asarray(stats["q99"], np.float32)
        constant = np.asarray(stats["min"], np.float32) == np.asarray(stats["max"], np.float32)
        mask = np.asarray(stats.get("mask", np.ones_like(lo, bool)), bool)
    except KeyError as err:
        raise ValueError(f"action statistics lack {err.args[0]!r}; expected q01, q99, min, max (and mask)") from None
    if not lo.shape == hi.shape == constant.shape == mask.shape:
        raise ValueError(f"action statistics have mismatched shapes q01 {lo.shape}, q99 {hi.shape}, "
                         f"min/max {constant.shape}, mask {mask.shape}")
    # Files are checked when read (stats.load_dataset_statistics); this backstop keeps statistics from any other
    # source (a checkpoint's assets, a caller's dict) from turning actions into NaN or mirrored values silently.
    bad = np.flatnonzero(~(np.isfinite(lo) & np.isfinite(hi)) | (lo > hi))
    if bad.size:
        d = int(bad[0])
        raise ValueError(f"action statistics are damaged in dimension {d}: q01 {lo[d]:.6g}, q99 {hi[d]:.6g} (need "
                         "finite bounds with q01 <= q99)")
    return lo, hi, constant, mask


def normalize_actions(actions: np.ndarray, stats: Mapping) -> np.ndarray:
    """[..., D] -> [..., D]. Masked dims: ``clip(2 (x - q01) / (q99 - q01 + 1e-8) - 1, -1, 1)``, and 0 where the
    dataset never varies (min == max, e.g. jaco_play's rotations). Unmasked dims (the gripper) pass through.

    Unlike OpenVLA, an unmasked constant dimension is not zeroed: a dataset whose gripper is always open would
    otherwise train "closed" (0).
    """
    lo, hi, constant, mask = _arrays(stats)
    actions = np.asarray(actions, dtype=np.float32)
    if actions.shape[-1] != lo.shape[0]:
        raise ValueError(f"actions have {actions.shape[-1]} dims, statistics {lo.shape[0]}")
    scaled = np.clip(2 * (actions - lo) / (hi - lo + 1e-8) - 1, -1, 1)
    out = np.where(mask, scaled, actions)
    return np.where(mask & constant, 0.0, out).astype(np.float32)


def unnormalize(normalized, lo, hi, mask, *, xp=np):
    """The inverse on arrays: ``0.5 (n + 1) (q99 - q01) + q01`` where ``mask``, else ``n`` as it is. ``xp`` is numpy
    or ``jax.numpy`` (the train step de-normalizes its predictions in the jitted program with the same formula)."""
    return xp.where(mask, 0.5 * (normalized + 1) * (hi - lo) + lo, normalized)


def unnormalize_actions(normalized: np.ndarray, stats: Mapping) -> np.ndarray:
    """Inverse on masked dims: ``0.5 (n + 1) (q99 - q01) + q01``; unmasked dims pass through."""
    lo, hi, _, mask = _arrays(stats)
    return unnormalize(np.asarray(normalized, dtype=np.float32), lo, hi, mask).astype(np.float32)
