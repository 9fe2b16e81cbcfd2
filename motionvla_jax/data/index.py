"""The step index: one small int array of ``(episode, step)`` rows per dataset, built once from episode lengths.

Building it reads every episode once without decoding its images (they stay encoded bytes), so bad episodes (empty,
non-finite actions or states, missing instruction, wrong shapes) are found here, counted and left out; later stages
only see good episodes. Long builds print progress with counts and an ETA.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable

import numpy as np

from motionvla_jax.progress import progress as make_progress
from motionvla_jax.data.episode import StandardEpisode
from motionvla_jax.data.errors import DataError
from motionvla_jax.data.skips import SkipCounter, reason_of

logger = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class StepIndex:
    """Every usable step of one dataset: ``rows[i] = (episode, step)``, episodes in source order."""

    dataset: str
    rows: np.ndarray  # int32 [N, 2]
    episode_lengths: np.ndarray  # int32 [num_episodes]; 0 for a skipped episode

    def __post_init__(self):
        if self.rows.ndim != 2 or self.rows.shape[1] != 2 or self.rows.dtype != np.int32:
            raise ValueError(f"StepIndex {self.dataset!r}: rows must be int32 [N, 2], got {self.rows.dtype} "
                             f"{self.rows.shape}")

    def __len__(self) -> int:
        return int(self.rows.shape[0])

    @property
    def num_episodes(self) -> int:
        return int(np.count_nonzero(self.episode_lengths))


def rows_from_lengths(lengths: np.ndarray) -> np.ndarray:
    """Episode lengths [E] -> int32 [sum(lengths), 2] rows ``(episode, step)`` in order (zero lengths add none)."""
    lengths = np.asarray(lengths, dtype=np.int64)
    if lengths.ndim != 1 or np.any(lengths < 0):
        raise ValueError(f"episode lengths must be a 1-D array of non-negative ints, got {lengths}")
    episodes = np.repeat(np.arange(lengths.size, dtype=np.int64), lengths)
    starts = np.cumsum(lengths) - lengths  # first row of each episode
    steps = np.arange(episodes.size, dtype=np.int64) - np.repeat(starts, lengths)
    return np.stack([episodes, steps], axis=1).astype(np.int32)


def build_index(
    dataset: str,
    num_episodes: int,
    load_episode: Callable[[int], StandardEpisode],
    *,
    skips: SkipCounter,
    strict: bool = False,
    progress_every_s: float = 10.0,
) -> StepIndex:
    """Reads episodes ``0 .. num_episodes-1`` with ``load_episode`` (images left encoded) and indexes their steps.

    A ``DataError`` from an episode skips it and is counted in ``skips`` under ``(dataset, reason)``; with ``strict``
    it is raised as is (it names dataset, episode, step and field).
    """
    lengths = np.zeros(num_episodes, dtype=np.int32)
    with make_progress(num_episodes, f"indexing {dataset}", every_s=progress_every_s, unit="episode") as progress:
        for episode in range(num_episodes):
            try:
                lengths[episode] = len(load_episode(episode))
            except DataError as err:
                if strict:
                    raise
                skips.add(dataset, reason_of(err))
                logger.debug("skipping %s", err)
            progress.update()
    return StepIndex(dataset=dataset, rows=rows_from_lengths(lengths), episode_lengths=lengths)
