"""Sliding-window reductions without a loop over steps.

A window of w steps at step t is `forward` (steps t .. t+w-1) or `backward` (steps t-w+1 .. t). The fixed
baseline uses running sums over padded batches [B, T, K] (`prefix_sums`, `window_sums`, `window_edge`).
The adaptive labeler uses `SlidingWindows` on flat, zero-padded [N, K] chunks: numpy's cumsum is a slow scalar
loop (about 10-15 ns per value here), while the shifted elementwise passes of a doubling scheme are SIMD.
"""

from __future__ import annotations

import numpy as np

from motionvla_jax.motion.config import Direction


def prefix_sums(x: np.ndarray) -> np.ndarray:
    """[B, T+1, ...] running sums along axis 1 with a leading 0: the input of `window_sums`."""
    csum = np.zeros((x.shape[0], x.shape[1] + 1) + x.shape[2:], dtype=x.dtype)
    np.cumsum(x, axis=1, out=csum[:, 1:])
    return csum


def window_sums(csum: np.ndarray, w: int, direction: Direction) -> np.ndarray:
    """Sum of x[:, s] over the window of step t, for every t, from csum = prefix_sums(x) of a zero-padded x."""
    steps = csum.shape[1] - 1
    out = np.empty((csum.shape[0], steps) + csum.shape[2:], dtype=csum.dtype)
    full = max(0, steps - w + 1)  # steps whose window fits inside [0, T)
    if direction == "forward":
        np.subtract(csum[:, w:], csum[:, :full], out=out[:, :full])
        np.subtract(csum[:, steps:], csum[:, full:steps], out=out[:, full:])
    else:
        head = min(w - 1, steps)  # steps whose window starts before 0
        np.subtract(csum[:, 1:head + 1], csum[:, :1], out=out[:, :head])
        np.subtract(csum[:, w:], csum[:, :steps - head], out=out[:, head:])
    return out


def window_edge(x: np.ndarray, lengths: np.ndarray, w: int, direction: Direction) -> np.ndarray:
    """x at the far edge of each step's window: x[min(t+w, L-1)] forward, x[max(t-w, 0)] backward; x is [B, T]."""
    steps = x.shape[1]
    t = np.arange(steps)[None, :]
    if direction == "forward":
        idx = np.minimum(t + w, np.maximum(lengths[:, None] - 1, 0))
    else:
        idx = np.maximum(t - w, 0)
    return np.take_along_axis(x, idx, axis=1)


class SlidingWindows:
    """Forward sliding reductions of x [..., N] along the last axis: `window(w)[..., i] = op(x_i, ..., x_{i+w-1})`.

    `op` is an associative binary ufunc (np.add, np.logical_and, np.minimum, ...). The power-of-two blocks
    x[..., i .. i+2^k-1] are built once by doubling and shared by every window length, so one window costs about
    log2(w) shifted passes. Steps i > N - w hold partial results: callers pad the end with w - 1 steps they ignore.
    """

    def __init__(self, x: np.ndarray, op, buffer=None) -> None:
        """buffer(key, like) -> an array shaped like `like` to write into (default: a new one); callers pass
        one that reuses memory across calls, since fresh large arrays cost page faults."""
        self._op = op
        self._blocks = [x]
        self._buffer = buffer or (lambda key, like: np.empty_like(like))

    def _block(self, k: int) -> np.ndarray:
        while len(self._blocks) <= k:
            prev, step = self._blocks[-1], 1 << (len(self._blocks) - 1)
            nxt = self._buffer(f"block{len(self._blocks)}", prev)
            lim = max(prev.shape[-1] - step, 0)
            self._op(prev[..., :lim], prev[..., step:], out=nxt[..., :lim])
            nxt[..., lim:] = prev[..., lim:]
            self._blocks.append(nxt)
        return self._blocks[k]

    def window(self, w: int) -> np.ndarray:
        """The reduction over every window of w >= 1 steps; may be a shared buffer, so do not write into it."""
        parts = [k for k in range(w.bit_length()) if w >> k & 1][::-1]  # largest block first
        first = self._block(parts[0])
        if len(parts) == 1:
            return first
        out, offset = self._buffer(f"window{w}", first), 1 << parts[0]
        for j, k in enumerate(parts[1:]):
            lim = max(first.shape[-1] - offset, 0)
            self._op(first[..., :lim] if j == 0 else out[..., :lim], self._block(k)[..., offset:], out=out[..., :lim])
            if j == 0:
                out[..., lim:] = first[..., lim:]
            offset += 1 << k
        return out


def shift_steps(x: np.ndarray, k: int, fill) -> np.ndarray:
    """y[..., i] = x[..., i - k] for k >= 0 (the first k steps get `fill`): turns forward windows into backward
    ones and windows that start at t into windows that end or centre at t."""
    if k == 0:
        return x
    out = np.empty_like(x)
    out[..., k:] = x[..., :x.shape[-1] - k]
    out[..., :k] = fill
    return out
