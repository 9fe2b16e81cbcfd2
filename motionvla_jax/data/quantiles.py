"""Exact quantiles of data split over several readers, in bounded memory: a radix select over order-preserving keys.

``np.quantile`` needs every value in one array; a dataset sharded over the processes of a multi-host job has none
of them in one place, and the usual ways out are approximate (openpi's fixed-bin histograms, LeRobot's min/max
envelope of per-file quantiles). Here each float64 value is mapped to a uint64 key that sorts like the value
(``order_keys``). Counting the top ``DIGIT_BITS`` bits of the keys gives a histogram whose bins do not depend on
the data, so the histograms of all readers add up exactly; the bin holding a target rank is then known, and only
the values in that bin are gathered and sorted (or, where the bin is still too large, its next ``DIGIT_BITS`` bits
are counted in another pass). The two order statistics around each quantile's virtual index are combined with
numpy's own ``linear`` interpolation, so the result equals ``np.quantile`` over the concatenated data bit for bit.

Everything here is numpy over arrays handed in; reading the shards and moving histograms between processes belong
to the caller (``data.stats_sharded``).
"""

from __future__ import annotations

import dataclasses

import numpy as np

KEY_BITS = 64
DIGIT_BITS = 16  # bits resolved per histogram pass: 65536 bins per dimension and target
_SIGN = np.uint64(1 << 63)


def order_keys(values: np.ndarray) -> np.ndarray:
    """uint64 keys of float64 ``values`` that sort as the values do (negative floats: all bits flipped; positive:
    the sign bit set). NaN has no place in an order and is refused by the callers."""
    bits = np.ascontiguousarray(values, dtype=np.float64).view(np.uint64)
    return np.where(bits & _SIGN, ~bits, bits | _SIGN)


def key_values(keys: np.ndarray) -> np.ndarray:
    """The float64 values of ``order_keys`` keys."""
    keys = np.asarray(keys, np.uint64)
    return np.where(keys & _SIGN, keys & ~_SIGN, ~keys).view(np.float64)


def quantile_positions(n: int, q: float) -> tuple[int, int, float]:
    """(lower index, upper index, weight) of quantile ``q`` of ``n`` sorted values, as ``np.quantile``'s default
    ``linear`` method computes them: virtual index ``(n - 1) * q``, its floor, the next index (both clipped to the
    last value) and the fractional part."""
    if n < 1:
        raise ValueError("quantile of no values")
    if not 0.0 <= q <= 1.0:
        raise ValueError(f"quantile {q} outside [0, 1]")
    virtual = (n - 1) * float(q)
    lower = int(np.floor(virtual))
    if virtual >= n - 1:
        lower = n - 1
    upper = min(lower + 1, n - 1)
    return lower, upper, virtual - lower


def interpolate(a: float, b: float, t: float) -> float:
    """numpy's ``_lerp`` (the linear method's interpolation) on float64 scalars: ``a + (b - a) t``, computed from
    ``b`` for ``t >= 0.5``, so that results match ``np.quantile`` exactly."""
    a, b, t = np.float64(a), np.float64(b), np.float64(t)
    diff = b - a
    return float(b - diff * (1 - t)) if t >= 0.5 else float(a + diff * t)


@dataclasses.dataclass
class Moments:
    """count, mean, M2 (sum of squared deviations), min and max per dimension; merged exactly in count and
    extremes, and stably (Chan et al.) in the moments."""
    count: int
    mean: np.ndarray
    m2: np.ndarray
    minimum: np.ndarray
    maximum: np.ndarray

    @classmethod
    def of(cls, values: np.ndarray) -> Moments:
        values = np.asarray(values, np.float64)
        if values.shape[0] == 0:
            dims = values.shape[1]
            return cls(0, np.zeros(dims), np.zeros(dims), np.full(dims, np.inf), np.full(dims, -np.inf))
        mean = values.mean(0)
        return cls(values.shape[0], mean, ((values - mean) ** 2).sum(0), values.min(0), values.max(0))

    def merge(self, other: Moments) -> Moments:
        if other.count == 0:
            return self
        if self.count == 0:
            return other
        count = self.count + other.count
        delta = other.mean - self.mean
        mean = self.mean + delta * (other.count / count)
        m2 = self.m2 + other.m2 + delta**2 * (self.count * other.count / count)
        return Moments(count, mean, m2, np.minimum(self.minimum, other.minimum),
                       np.maximum(self.maximum, other.maximum))

    def std(self) -> np.ndarray:
        return np.sqrt(self.m2 / max(self.count, 1))


@dataclasses.dataclass(frozen=True)
class Target:
    """One order statistic still being searched: of dimension ``dim``, the ``rank``-th smallest value among those
    whose keys start with ``prefix`` (the top ``bits`` bits)."""
    dim: int
    rank: int
    prefix: int = 0
    bits: int = 0


def digit_histograms(values: np.ndarray, targets: list[Target]) -> np.ndarray:
    """[len(targets), 2**DIGIT_BITS] counts of the next digit of the keys that match each target's prefix."""
    out = np.zeros((len(targets), 1 << DIGIT_BITS), np.int64)
    values = np.asarray(values, np.float64)
    for i, target in enumerate(targets):
        keys = _matching(order_keys(values[:, target.dim]), target)
        shift = KEY_BITS - target.bits - DIGIT_BITS
        out[i] = np.bincount(((keys >> np.uint64(shift)) & np.uint64((1 << DIGIT_BITS) - 1)).astype(np.int64),
                             minlength=1 << DIGIT_BITS)
    return out


def refine(targets: list[Target], histograms: np.ndarray) -> tuple[list[Target], np.ndarray]:
    """Each target narrowed by one digit from the (merged, all-reader) histogram of its prefix: the bin holding its
    rank becomes the new prefix and the rank is counted within it. Also returns the new bins' counts."""
    out, counts = [], np.zeros(len(targets), np.int64)
    for i, target in enumerate(targets):
        cumulative = np.cumsum(histograms[i])
        if target.rank >= cumulative[-1]:
            raise ValueError(f"rank {target.rank} of dimension {target.dim} beyond the {cumulative[-1]} counted values")
        digit = int(np.searchsorted(cumulative, target.rank, side="right"))
        below = int(cumulative[digit - 1]) if digit else 0
        out.append(Target(target.dim, target.rank - below, (target.prefix << DIGIT_BITS) | digit,
                          target.bits + DIGIT_BITS))
        counts[i] = histograms[i, digit]
    return out, counts


def candidates(values: np.ndarray, target: Target) -> np.ndarray:
    """This reader's values of ``target``'s dimension whose keys carry its prefix (what is gathered to select it)."""
    return key_values(_matching(order_keys(np.asarray(values, np.float64)[:, target.dim]), target))


def select(gathered: list[np.ndarray], target: Target) -> float:
    """The target's value from every reader's candidates (``candidates``): its rank in their sorted union."""
    union = np.sort(np.concatenate(gathered))
    if target.rank >= union.size:
        raise ValueError(f"rank {target.rank} of dimension {target.dim} beyond the {union.size} gathered candidates")
    return float(union[target.rank])


def settled(target: Target) -> float | None:
    """The value of a target whose prefix is a whole key (every value in its bin is the same), else None."""
    return float(key_values(np.uint64(target.prefix))) if target.bits >= KEY_BITS else None


def _matching(keys: np.ndarray, target: Target) -> np.ndarray:
    if target.bits == 0:
        return keys
    return keys[(keys >> np.uint64(KEY_BITS - target.bits)) == np.uint64(target.prefix)]
