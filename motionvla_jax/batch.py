"""The training batch: one fixed-shape container shared by the data pipeline and the model.

The same shapes flow on one CPU and on a pod; only the sharding of the leading axis changes.
Targets follow the next-token convention: ``loss_mask[b, t]`` is True when ``tokens[b, t]`` is a
target, i.e. it is predicted from the model output at text position ``t - 1``.

``wrist_images`` and ``state`` are optional (``None``: the paper's primary-camera-only setup). ``None`` is an
empty pytree node, so jit, ``jax.tree.map`` and the batch sharding treat a batch without them exactly as before.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Batch:
    images: np.ndarray  # uint8 [B, H, W, 3], primary camera, already resized (224 by default)
    tokens: np.ndarray  # int32 [B, L], right-padded with the tokenizer's pad id
    lengths: np.ndarray  # int32 [B], valid tokens per row; attention comes from this, never from the pad id
    loss_mask: np.ndarray  # bool [B, L], True where tokens[b, t] is a training target
    actions: np.ndarray  # float32 [B, 7], normalized action targets in [-1, 1] (gripper raw 0/1)
    motion_codes: np.ndarray  # int8 [B, 6], structured motion label of the step (x, y, z, tilt, rotate, gripper)
    dataset_index: np.ndarray  # int32 [B], index into the mixture's dataset list
    wrist_images: np.ndarray | None = None  # uint8 [B, H, W, 3], second camera, same size as images (optional)
    state: np.ndarray | None = None  # float32 [B, S], proprio vector normalized with its q01/q99 (optional)

    @property
    def batch_size(self) -> int:
        return int(self.tokens.shape[0])

    @property
    def seq_len(self) -> int:
        return int(self.tokens.shape[1])
