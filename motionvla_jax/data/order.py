"""Reading order of one dataset's steps: episodes shuffled globally, steps shuffled within blocks of episodes.

A record needs its whole episode (one tfds record holds all steps, and the motion codes need the whole path), so a
step-level global shuffle would read and label a full episode for almost every sample. Shuffling episodes
globally and steps only within blocks of ``block_episodes`` episodes lets the loader's per-episode cache serve
every step of an episode from one read, while batches still mix ``block_episodes`` episodes (OpenVLA itself mixes
frames through a finite shuffle buffer over trajectories read in order). Each epoch draws a new order from
``(seed, epoch)``; a block as large as the dataset gives a plain global step shuffle.
"""

from __future__ import annotations

import threading

import grain
import numpy as np


def block_shuffle_order(episode_lengths: np.ndarray, block_episodes: int, rng: np.random.Generator) -> np.ndarray:
    """A permutation of the rows of episodes laid out in order (lengths [E], zero = absent), as int64 [N].

    Draws, in this order: a permutation of the present episodes, then one uniform key per row; rows are
    sorted by (block of their episode in the permuted order, key).
    """
    lengths = np.asarray(episode_lengths, dtype=np.int64)
    starts = np.cumsum(lengths) - lengths
    present = np.flatnonzero(lengths)
    episodes = present[rng.permutation(present.size)]
    lens = lengths[episodes]
    total = int(lens.sum())
    # Row ids of the permuted episodes, laid end to end: start of each episode + offset inside it.
    offset_in_episode = np.arange(total) - np.repeat(np.cumsum(lens) - lens, lens)
    rows = np.repeat(starts[episodes], lens) + offset_in_episode
    block = np.repeat(np.arange(episodes.size) // block_episodes, lens)
    keys = rng.random(total)
    return rows[np.lexsort((keys, block))]


def budget_blocks(frames: int, probabilities, mean_lengths) -> list[int]:
    """Episodes per block for each dataset of a mixture from a frame budget (see ``PipelineConfig.shuffle_frames``):
    a reader needs about one block of each dataset resident, so the budget is split by sampling probability."""
    return [max(1, int(round(frames * float(p) / max(float(m), 1.0)))) for p, m in zip(probabilities, mean_lengths)]


def budget_cache(blocks) -> int:
    """Episode-cache capacity for those blocks: one block per dataset, 10% more, and one spare episode each."""
    return int(np.ceil(1.1 * sum(blocks))) + len(blocks)


class BlockShuffleMapDataset(grain.MapDataset):
    """The rows of one dataset in block-shuffled order; index ``i >= len`` reads epoch ``i // len``."""

    def __init__(self, rows: np.ndarray, episode_lengths: np.ndarray, block_episodes: int, seed: int):
        super().__init__()
        if block_episodes < 1:
            raise ValueError(f"block_episodes must be >= 1, got {block_episodes}")
        if int(np.sum(episode_lengths)) != len(rows):
            raise ValueError(f"{len(rows)} rows but the episode lengths add up to {int(np.sum(episode_lengths))}")
        self._rows = rows
        self._lengths = np.asarray(episode_lengths)
        self._block = int(block_episodes)
        self._seed = int(seed)
        self._orders: dict[int, np.ndarray] = {}
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._rows)

    def __str__(self) -> str:
        return f"BlockShuffleMapDataset(block_episodes={self._block})"

    def __getstate__(self):
        # The epoch orders are recomputed where needed (worker processes); a lock cannot be pickled.
        return {k: v for k, v in self.__dict__.items() if k not in ("_orders", "_lock")}

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._orders, self._lock = {}, threading.Lock()

    def epoch_order(self, epoch: int) -> np.ndarray:
        with self._lock:
            if epoch not in self._orders:
                if len(self._orders) >= 2:  # readers are at most one epoch boundary apart
                    self._orders.pop(min(self._orders))
                rng = np.random.default_rng([self._seed, epoch])
                self._orders[epoch] = block_shuffle_order(self._lengths, self._block, rng)
            return self._orders[epoch]

    def __getitem__(self, index):
        if isinstance(index, slice):
            return self.slice(index)
        epoch, position = divmod(int(index), len(self._rows))
        return self._rows[self.epoch_order(epoch)[position]]
