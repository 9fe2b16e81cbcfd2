"""Resampling of learned ViT position embeddings to another patch grid, once, at import time.

The math is the antialiased bicubic resize that timm's ``resample_abs_pos_embed`` runs through
``torch.nn.functional.interpolate(mode="bicubic", antialias=True, align_corners=False)``: a separable
filter with Keys' cubic kernel (a = -0.5), stretched by the scale factor when shrinking, weights
renormalized over the taps that fall inside the grid (no edge clamping). Pure numpy, float64 inside.
"""

from __future__ import annotations

import numpy as np

_KEYS_A = -0.5  # the antialias path of torch (and PIL) uses a = -0.5, not the -0.75 of plain bicubic


class PosEmbedShapeError(ValueError):
    """A position embedding whose shape does not fit the grid it is said to have."""


def _keys_cubic(x: np.ndarray) -> np.ndarray:
    x = np.abs(x)
    a = _KEYS_A
    near = ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
    far = (((x - 5.0) * x + 8.0) * x - 4.0) * a
    return np.where(x < 1.0, near, np.where(x < 2.0, far, 0.0))


def antialias_bicubic_matrix(in_size: int, out_size: int) -> np.ndarray:
    """The [out_size, in_size] float64 matrix of one axis of the antialiased bicubic resize."""
    if in_size < 1 or out_size < 1:
        raise PosEmbedShapeError(f"resize sizes must be positive, got in_size={in_size}, out_size={out_size}")
    scale = in_size / out_size
    stretch = max(scale, 1.0)  # widen the kernel only when shrinking: that is the antialiasing
    support = 2.0 * stretch
    matrix = np.zeros((out_size, in_size), dtype=np.float64)
    for i in range(out_size):
        center = scale * (i + 0.5)
        # int() truncates toward zero like the int64 cast in torch; the clamp keeps it in the grid
        lo = max(int(center - support + 0.5), 0)
        hi = min(int(center + support + 0.5), in_size)
        taps = np.arange(lo, hi)
        weights = _keys_cubic((taps - center + 0.5) / stretch)
        matrix[i, lo:hi] = weights / weights.sum()
    return matrix


def resample_grid(grid: np.ndarray, out_hw: tuple[int, int]) -> np.ndarray:
    """Resize a [H, W, C] grid of embeddings to [out_h, out_w, C]; returns the input dtype."""
    if grid.ndim != 3:
        raise PosEmbedShapeError(f"expected a [H, W, C] grid, got shape {grid.shape}")
    out_h, out_w = out_hw
    rows = antialias_bicubic_matrix(grid.shape[0], out_h)
    cols = antialias_bicubic_matrix(grid.shape[1], out_w)
    resized = np.einsum("oh,hwc,pw->opc", rows, grid.astype(np.float64), cols)
    return resized.astype(grid.dtype)


def resample_pos_embed(
    pos_embed: np.ndarray, in_hw: tuple[int, int], out_hw: tuple[int, int], *, name: str = "pos_embed"
) -> np.ndarray:
    """Resample a [N, C] patch position table laid out row-major over ``in_hw`` to ``out_hw``.

    Only patch positions go in: prefix-token rows (CLS) must be split off by the caller.
    Returns [out_h * out_w, C]; a same-size call returns the input unchanged.
    """
    if pos_embed.ndim != 2 or pos_embed.shape[0] != in_hw[0] * in_hw[1]:
        raise PosEmbedShapeError(
            f"{name}: expected [{in_hw[0]}*{in_hw[1]}={in_hw[0] * in_hw[1]}, C] patch positions, got {pos_embed.shape}"
        )
    if tuple(in_hw) == tuple(out_hw):
        return pos_embed
    grid = pos_embed.reshape(in_hw[0], in_hw[1], pos_embed.shape[1])
    return resample_grid(grid, out_hw).reshape(out_hw[0] * out_hw[1], pos_embed.shape[1])


def square_grid(num_positions: int, *, name: str = "pos_embed") -> tuple[int, int]:
    """The (side, side) grid of a square position table; checkpoints store no grid shape."""
    side = int(round(num_positions**0.5))
    if side * side != num_positions:
        raise PosEmbedShapeError(f"{name}: {num_positions} patch positions do not form a square grid")
    return side, side


class PreparedCheckpoint:
    """A checkpoint reader as the mapping engine should see it at import.

    ``replaced`` holds tensors rewritten at import (a resampled or folded position table) under their
    checkpoint names, or derived ones under new names (timm's fused qkv cut into q, k, v); names matching ``skip`` (regexes) are hidden because the model deliberately has no
    place for them (heads, final norms, blocks after the feature block). ``skipped`` lists what was hidden.
    """

    def __init__(self, reader, *, replaced: dict[str, np.ndarray], skip: list[str]):
        import re

        patterns = [re.compile(p) for p in skip]
        self._reader = reader
        self._replaced = dict(replaced)
        names = reader.keys()
        self.skipped = sorted(n for n in names if any(p.fullmatch(n) for p in patterns))
        self._keys = sorted((set(names) - set(self.skipped)) | set(self._replaced))

    def keys(self) -> list[str]:
        return list(self._keys)

    def get(self, name: str) -> np.ndarray:
        return self._replaced[name] if name in self._replaced else self._reader.get(name)
