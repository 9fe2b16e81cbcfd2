"""Action values in [-1, 1] <-> action token ids, with OpenVLA's binning (REFERENCE_ALGORITHMS.md §2.1).

256 edges ``linspace(-1, 1, 256)``, ``digitize``, reversed ids (``a = +1`` gives the first action id, ``a = -1`` the
last) and decoding to the 255 bin centres. Ids are computed directly, never via strings.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from motionvla_jax.tokens.qwen import QWEN


class ActionTokenError(ValueError):
    """An id outside the action token range, or non-finite action values."""


@dataclasses.dataclass(frozen=True)
class ActionTokenizer:
    begin_id: int = QWEN.action_begin
    num_bins: int = QWEN.num_action_tokens

    def __post_init__(self):
        if self.num_bins < 2 or self.begin_id < 0:
            raise ValueError(f"ActionTokenizer: need num_bins >= 2 and begin_id >= 0, got {self.num_bins}, "
                             f"{self.begin_id}")

    @property
    def edges(self) -> np.ndarray:
        return np.linspace(-1.0, 1.0, self.num_bins)

    @property
    def centers(self) -> np.ndarray:
        edges = self.edges
        return ((edges[:-1] + edges[1:]) / 2).astype(np.float32)

    @property
    def end_id(self) -> int:
        """One past the last action id."""
        return self.begin_id + self.num_bins

    def encode(self, values: np.ndarray) -> np.ndarray:
        """Normalized values [..., D] -> int32 ids [..., D]; values are clipped to [-1, 1] first."""
        values = np.asarray(values, dtype=np.float64)
        if not np.isfinite(values).all():
            raise ActionTokenError(f"cannot tokenize non-finite action values: {values[~np.isfinite(values)][:4]}")
        digit = np.digitize(np.clip(values, -1.0, 1.0), self.edges)  # in [1, num_bins]
        return (self.end_id - digit).astype(np.int32)

    def decode(self, ids: np.ndarray) -> np.ndarray:
        """int ids [..., D] -> float32 bin centres [..., D]."""
        ids = np.asarray(ids)
        if not self.is_action(ids).all():
            bad = ids[~self.is_action(ids)]
            raise ActionTokenError(f"ids {bad[:4].tolist()} are not action tokens [{self.begin_id}, {self.end_id})")
        index = np.clip(self.end_id - ids - 1, 0, self.num_bins - 2)
        return self.centers[index]

    def is_action(self, ids: np.ndarray) -> np.ndarray:
        ids = np.asarray(ids)
        return (ids >= self.begin_id) & (ids < self.end_id)
