"""On-disk cache of a dataset's index pass: episode lengths, skip counts and the labeler-signal quantiles.

Indexing reads every episode of a split; on a real dataset that is the whole dataset, so it is done once and
cached beside the data (like the statistics), keyed by the dataset's info, the split, the standardization's source
and the labeler-signal code. A changed dataset or transform gets a new key, hence a fresh index.
"""

from __future__ import annotations

import inspect
import json
import logging
from pathlib import Path

import numpy as np

from motionvla_jax import atomic
from motionvla_jax.data import cache

CACHE_VERSION = "motionvla-index-1"

logger = logging.getLogger(__name__)


def cache_file(source, split: str, signal_code: tuple) -> Path | None:
    """Where the index of a ``sources.StandardSource`` is cached, or None for other sources (nothing to key on)."""
    from motionvla_jax.data import stats
    from motionvla_jax.data.sources import StandardSource

    if not isinstance(source, StandardSource):
        return None
    path = Path(source.raw.path)
    digest = cache.key(CACHE_VERSION, stats.statistics_key(path, source.spec, split),
                       *(part if isinstance(part, str) else inspect.getsource(part) for part in signal_code))
    return cache.location(path, f"motionvla_index_{digest[:32]}.npz")


def load(path: Path | None) -> tuple[np.ndarray, dict[str, int], np.ndarray, np.ndarray] | None:
    """(episode lengths, {reason: count}, signal q01, signal q99), or None when there is no readable cache."""
    if path is None or not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            lengths = data["lengths"].astype(np.int32)
            skipped = json.loads(str(data["skips"]))
            q01, q99 = np.asarray(data["q01"], np.float32), np.asarray(data["q99"], np.float32)
        if lengths.ndim != 1 or not isinstance(skipped, dict) or q01.shape != q99.shape \
                or not all(isinstance(v, int) for v in skipped.values()) or np.any(lengths < 0):
            raise ValueError("unexpected content")
    except Exception as err:  # noqa: BLE001 - BadZipFile, EOFError, zlib.error, ...: a damaged cache is rebuilt
        logger.warning("ignoring damaged index cache %s (%s: %s); rebuilding it", path, type(err).__name__, err)
        return None
    return lengths, skipped, q01, q99


def save(path: Path | None, lengths: np.ndarray, skipped: dict[str, int], q01: np.ndarray, q99: np.ndarray) -> None:
    if path is None:
        return
    try:
        with atomic.atomic_path(path, ".npz") as tmp:  # a concurrent reader sees the old file or a whole new one
            np.savez(tmp, lengths=np.asarray(lengths, np.int32), skips=json.dumps(skipped), q01=q01, q99=q99)
    except OSError as err:  # a cache is an optimization: an unwritable one costs a re-index next time, no more
        logger.warning("index cache not written: %s", err)
