"""Periodic held-out evaluation during training, as an evaluator object that yields ``(name, value)`` pairs.

big_vision's habit: the loop does not know what an evaluator measures, it logs what ``run`` yields. The held-out
pipeline reads ``eval.split`` with no augmentation and no shuffling, and each run starts from its beginning, so every
evaluation scores the same ``eval.batches`` batches. It is built (and the split checked) before training compiles.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Sequence

import jax
import jax.numpy as jnp

from motionvla_jax.train.config import TrainConfig, TrainConfigError, data_config
from motionvla_jax.train.step import finish_metrics


class HeldOutEvaluator:
    """Token loss, motion and action accuracy, and de-normalized action L1 on the held-out split."""

    def __init__(self, config: TrainConfig, datasets: Sequence[str]):
        from motionvla_jax.data.llava import open_pipeline

        self.config = config

        data = dataclasses.replace(data_config(config), datasets=tuple(datasets), split=config.eval.split,
                                   augment=False, shuffle=False, num_epochs=None)
        try:
            self.pipeline = open_pipeline(data, config.vlm)
        except (ValueError, FileNotFoundError) as err:
            raise TrainConfigError(f"eval.split: the held-out split {config.eval.split!r} cannot be read ({err}); "
                                   f"set --eval.split or --eval.every 0") from None
        if self.pipeline.datasets != tuple(datasets):
            raise TrainConfigError(f"eval.split: {config.eval.split!r} lacks datasets "
                                   f"{sorted(set(datasets) - set(self.pipeline.datasets))}")

    def run(self, trainer, trainable, rest) -> Iterator[tuple[str, float]]:
        from motionvla_jax.data.sharding import to_global

        iterator = iter(self.pipeline)
        sums = None
        for _ in range(self.config.eval.batches):
            batch = to_global(next(iterator), trainer.mesh)
            out = trainer.eval_fn(trainable, rest, batch, trainer.table)
            sums = out if sums is None else jax.tree.map(jnp.add, sums, out)
        for name, value in finish_metrics(jax.device_get(sums)).items():
            if name != "dropped_targets":
                yield f"eval/{name}", float(value)
