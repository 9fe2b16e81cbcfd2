"""Dataset mixture weights (OpenVLA's balance by size) and the mixed grain dataset."""

from __future__ import annotations

from collections.abc import Sequence

import grain
import numpy as np


def mixture_weights(weights: Sequence[float], sizes: Sequence[int], *, balance: bool = True) -> np.ndarray:
    """Sampling probability of each dataset: ``weights`` (times ``sizes`` when ``balance``), normalized to sum 1.

    With ``balance`` a dataset twice as large is sampled twice as often at equal weight, so every step of the
    mixture is seen about equally often (OpenVLA's ``balance_weights=True`` with sizes = number of transitions).
    """
    weights = np.asarray(weights, dtype=np.float64)
    sizes = np.asarray(sizes, dtype=np.float64)
    if weights.shape != sizes.shape or weights.ndim != 1 or weights.size == 0:
        raise ValueError(f"need one weight per dataset size, got {weights.shape} weights for {sizes.shape} sizes")
    if np.any(weights < 0) or not np.all(np.isfinite(weights)):
        raise ValueError(f"mixture weights must be finite and non-negative, got {weights.tolist()}")
    if np.any(sizes <= 0):
        raise ValueError(f"every dataset in a mixture needs at least one step, got sizes {sizes.astype(int).tolist()}")
    raw = weights * sizes if balance else weights
    if raw.sum() <= 0:
        raise ValueError(f"mixture weights {weights.tolist()} are all zero")
    return raw / raw.sum()


def mix(datasets: Sequence[grain.MapDataset], probabilities: Sequence[float]) -> grain.MapDataset:
    """Interleaves (already shuffled, infinitely repeated) datasets so each appears with its probability.

    grain's selection is deterministic: position k of the mixture always reads the same dataset and element, which
    keeps the mixture random-access and its checkpoint a single index. Zero-probability datasets are left out.
    """
    if len(datasets) != len(probabilities):
        raise ValueError(f"{len(datasets)} datasets but {len(probabilities)} probabilities")
    kept = [(ds, float(p)) for ds, p in zip(datasets, probabilities) if p > 0]
    if not kept:
        raise ValueError("mixture has no dataset with positive probability")
    if len(kept) == 1:
        return kept[0][0]
    return grain.MapDataset.mix([ds for ds, _ in kept], [p for _, p in kept])
