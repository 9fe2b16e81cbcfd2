"""Counting of skipped bad data, per dataset and per reason, with the counts in the logs.

Bad content is found in two places: while the index is built (records that fail their checksum, empty episodes,
non-finite or overflowing actions, missing instructions: the whole episode leaves the index) and while a record
is loaded in a worker (undecodable images, prompts longer than the sequence, episodes the motion labeler rejects).
Workers cannot share a counter with the main process, so a worker reports its skips as a dense int array
``[num_datasets, len(REASONS)]`` riding along with the next good record; ``SkipCounter.add_dense`` folds it in.

An iterator that is never closed is collected late, often only while the interpreter tears itself down, when the
modules' globals (``time``, ``logging``) are already gone. So the counts not yet logged are logged by an ``atexit``
hook, which runs before the teardown, and ``log()`` does nothing once the interpreter is finalizing.
"""

from __future__ import annotations

import atexit
import logging
import sys
import time
import weakref
from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from motionvla_jax.data import errors
from motionvla_jax.motion import MotionInputError

# Fixed order: the column of a reason in the dense per-worker count array.
REASONS = (
    "unknown_dataset",
    "empty_episode",
    "non_finite",
    "missing_instruction",
    "missing_field",
    "bad_shape",
    "undecodable_image",
    "prompt_too_long",
    "motion_label_error",
    "corrupt_record",
    "other_data_error",
)
REASON_INDEX = {reason: i for i, reason in enumerate(REASONS)}

logger = logging.getLogger(__name__)

# Counters alive now; the ones with counts not yet logged are logged at exit (see the module docstring).
_LIVE: weakref.WeakSet[SkipCounter] = weakref.WeakSet()


class PromptTooLongError(errors.DataError):
    """A step whose prompt does not fit the configured sequence length (a long instruction)."""


def reason_of(err: Exception) -> str:
    """The skip reason for a data error (the most specific class wins)."""
    if isinstance(err, errors.UnknownDatasetError):
        return "unknown_dataset"
    if isinstance(err, errors.CorruptRecordError):
        return "corrupt_record"
    if isinstance(err, errors.EmptyEpisodeError):
        return "empty_episode"
    if isinstance(err, errors.NonFiniteError):
        return "non_finite"
    if isinstance(err, errors.MissingFieldError):
        return "missing_instruction" if "instruction" in (err.field or "") else "missing_field"
    if isinstance(err, errors.ShapeError):
        return "bad_shape"
    if isinstance(err, errors.ImageDecodeError):
        return "undecodable_image"
    if isinstance(err, PromptTooLongError):
        return "prompt_too_long"
    if isinstance(err, MotionInputError):
        return "motion_label_error"
    return "other_data_error"


class SkipCounter:
    """Counts of skipped records keyed by ``(dataset, reason)``; logs them every ``log_every_s`` and on ``log()``."""

    def __init__(self, datasets: Sequence[str], *, log_every_s: float = 60.0):
        self.datasets = tuple(datasets)
        self.log_every_s = float(log_every_s)
        self._counts: dict[tuple[str, str], int] = {}
        self._last_log = time.monotonic()
        self._logged_total = 0  # total() at the last log: the exit hook logs only what no log has said yet
        _LIVE.add(self)

    def add(self, dataset: str, reason: str, count: int = 1) -> None:
        if reason not in REASON_INDEX:
            raise ValueError(f"unknown skip reason {reason!r}; known: {REASONS}")
        if count:
            key = (dataset, reason)
            self._counts[key] = self._counts.get(key, 0) + int(count)

    def add_dense(self, dense: np.ndarray) -> None:
        """Adds a ``[num_datasets, len(REASONS)]`` count array (as shipped by workers)."""
        dense = np.asarray(dense)
        if dense.shape != (len(self.datasets), len(REASONS)):
            raise ValueError(f"skip counts must have shape {(len(self.datasets), len(REASONS))}, got {dense.shape}")
        for d, r in zip(*np.nonzero(dense)):
            self.add(self.datasets[d], REASONS[r], int(dense[d, r]))

    def merge(self, other: SkipCounter | Mapping[tuple[str, str], int]) -> None:
        items = other.counts().items() if isinstance(other, SkipCounter) else other.items()
        for (dataset, reason), count in items:
            self.add(dataset, reason, count)

    def counts(self) -> dict[tuple[str, str], int]:
        return dict(sorted(self._counts.items()))

    def total(self, dataset: str | None = None) -> int:
        return sum(c for (d, _), c in self._counts.items() if dataset is None or d == dataset)

    def get(self, dataset: str, reason: str) -> int:
        return self._counts.get((dataset, reason), 0)

    def to_state(self) -> dict[str, int]:
        """JSON-friendly ``{"dataset/reason": count}`` (saved with the iterator state)."""
        return {f"{d}/{r}": c for (d, r), c in self.counts().items()}

    def load_state(self, state: Mapping[str, int]) -> None:
        self._counts = {}
        for key, count in state.items():
            dataset, _, reason = key.rpartition("/")
            self.add(dataset, reason, count)
        self._logged_total = self.total()  # restored counts were logged by the run that made them

    def summary(self) -> str:
        if not self._counts:
            return "no records skipped"
        parts = [f"{d}: {r}={c}" for (d, r), c in self.counts().items()]
        return f"skipped {self.total()} records/episodes (" + "; ".join(parts) + ")"

    def maybe_log(self) -> None:
        if time.monotonic() - self._last_log >= self.log_every_s:
            self.log()

    def log(self, *, _finalizing=sys.is_finalizing, _monotonic=time.monotonic) -> None:
        # Bound as defaults: during the interpreter's teardown the module globals may already be None.
        if _finalizing():
            return
        self._last_log = _monotonic()
        self._logged_total = self.total()
        (logger.warning if self._counts else logger.info)("data pipeline: %s", self.summary())


@atexit.register
def _log_unlogged_counts() -> None:
    """At exit, before the teardown: the skips of counters whose last counts no log has reported yet."""
    for counter in list(_LIVE):
        if counter.total() != counter._logged_total:
            counter.log()


def dense_counts(pairs: Iterable[tuple[int, str]], num_datasets: int) -> np.ndarray:
    """``[(dataset_index, reason), ...]`` -> the dense ``[num_datasets, len(REASONS)]`` int32 array."""
    dense = np.zeros((num_datasets, len(REASONS)), dtype=np.int32)
    for dataset_index, reason in pairs:
        dense[dataset_index, REASON_INDEX[reason]] += 1
    return dense
