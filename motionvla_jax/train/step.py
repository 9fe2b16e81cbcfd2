"""The jitted train and eval steps: loss on gathered targets, exact gradient accumulation, AdamW, metrics.

The step is one pure function ``(trainable, rest, opt_state, batch) -> (trainable, opt_state, metrics)`` with
explicit in/out shardings and the train state donated. Gradient accumulation scans over micro-batches and weights
each micro-batch's gradient by its share of the targets, so the result equals one big batch's masked-mean loss
(not a mean of micro-batch means). Micro-batch ``a`` takes rows ``a, a + A, a + 2A, ...``: every device keeps
contributing its own rows, no data moves between devices.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from motionvla_jax.batch import Batch
from motionvla_jax.data.normalize import unnormalize
from motionvla_jax.models.vla import action_targets, batch_logits, text_valid, token_metrics
from motionvla_jax.parallel.rules import constrain
from motionvla_jax.tokens import QWEN, ActionTokenizer
from motionvla_jax.train.state import Parts

ACTION_DIM = 7
# Summed per micro-batch, then divided by the totals (exact accumulation); the rest are recomputed from sums.
_SUMMED = ("nll_sum", "num_targets", "motion_correct", "action_correct", "num_motion_targets", "num_action_targets",
           "action_l1_sum", "action_rows", "dropped_targets")


def statistics_table(statistics: Sequence[Mapping[str, Any]]) -> dict[str, np.ndarray]:
    """Per-dataset de-normalization arrays ``q01, q99 [D, 7]`` and ``mask bool [D, 7]`` in mixture order."""
    q01 = np.stack([np.asarray(s["q01"], np.float32) for s in statistics])
    q99 = np.stack([np.asarray(s["q99"], np.float32) for s in statistics])
    mask = np.stack([np.asarray(s.get("mask", np.ones(q01.shape[1], bool)), bool) for s in statistics])
    return {"q01": q01, "q99": q99, "mask": mask}


def _unnormalize(values: jax.Array, dataset_index: jax.Array, table: Mapping[str, jax.Array]) -> jax.Array:
    lo, hi, mask = (table[k][dataset_index] for k in ("q01", "q99", "mask"))
    return unnormalize(values, lo, hi, mask, xp=jnp)


def batch_sums(model, batch: Batch, *, max_targets: int | None, table: Mapping[str, jax.Array],
               end_id: int = QWEN.im_end) -> dict:
    """Sums over one (micro-)batch: NLL, correct predictions and target counts (``vla.token_metrics``, the one
    definition of each metric), and the de-normalized action L1."""
    cfg = model.config
    logits, targets, mask, dropped = batch_logits(model, batch, max_targets=max_targets)
    _, m = token_metrics(logits, targets, mask, action_begin=cfg.action_begin,
                         num_action_tokens=cfg.num_action_tokens, end_id=end_id)
    predicted = jnp.argmax(logits, axis=-1).astype(jnp.int32)
    is_action = action_targets(targets, mask, action_begin=cfg.action_begin, num_action_tokens=cfg.num_action_tokens)

    # Action L1 in the dataset's own units: the first 7 action targets of a row are its action dimensions.
    order = jnp.argsort(~is_action, axis=1, stable=True)[:, :ACTION_DIM]
    has_action = jnp.sum(is_action, axis=1) >= ACTION_DIM
    codec = ActionTokenizer(begin_id=cfg.action_begin, num_bins=cfg.num_action_tokens)
    centers = jnp.asarray(codec.centers, jnp.float32)
    bins = jnp.clip(codec.end_id - jnp.take_along_axis(predicted, order, axis=1) - 1, 0, codec.num_bins - 2)
    pred = _unnormalize(centers[bins], batch.dataset_index, table)
    true = _unnormalize(batch.actions.astype(jnp.float32), batch.dataset_index, table)
    l1 = jnp.where(has_action, jnp.mean(jnp.abs(pred - true), axis=1), 0.0)
    sums = {k: m[k].astype(jnp.float32) for k in ("nll_sum", "num_targets", "motion_correct", "action_correct",
                                                   "num_motion_targets", "num_action_targets")}
    return {**sums, "action_l1_sum": jnp.sum(l1), "action_rows": jnp.sum(has_action).astype(jnp.float32),
            "dropped_targets": dropped.astype(jnp.float32)}


def finish_metrics(sums: Mapping[str, jax.Array]) -> dict[str, jax.Array]:
    """Means from the summed quantities (an accuracy over no targets is 0)."""
    targets = sums["num_targets"]
    return {
        "loss": sums["nll_sum"] / jnp.maximum(targets, 1),
        "motion_accuracy": sums["motion_correct"] / jnp.maximum(sums["num_motion_targets"], 1),
        "action_accuracy": sums["action_correct"] / jnp.maximum(sums["num_action_targets"], 1),
        "action_l1": sums["action_l1_sum"] / jnp.maximum(sums["action_rows"], 1),
        "num_targets": targets,
        "dropped_targets": sums["dropped_targets"],
    }


def num_targets(batch: Batch) -> jax.Array:
    return jnp.sum(batch.loss_mask[:, 1:] & text_valid(batch.tokens, batch.lengths)[:, 1:]).astype(jnp.float32)


def split_micro(batch: Batch, accum: int) -> Batch:
    """``[B, ...]`` -> ``[accum, B / accum, ...]``; micro-batch ``a`` holds rows ``a, a + accum, ...``."""
    def split(x):
        x = x.reshape(x.shape[0] // accum, accum, *x.shape[1:]).swapaxes(0, 1)
        return constrain(x, (None, "batch") + (None,) * (x.ndim - 2))
    return jax.tree.map(split, batch)


def make_train_step(parts: Parts, tx: optax.GradientTransformation, *, accum: int, max_targets: int | None,
                    schedule: optax.Schedule, dropout_seed: int | None = None) -> Callable:
    """The pure train step (not yet jitted): ``(trainable, rest, opt_state, step, batch, table) -> (trainable,
    opt_state, metrics)``. With ``dropout_seed`` the model's LoRA adapters drop inputs with keys derived from the
    seed, the step and the micro-batch (``models.lora.enable_dropout``), so a resumed run draws the same masks."""

    def micro_loss(trainable, rest, micro: Batch, table, total, key):
        model = parts.merge(trainable, rest)
        if key is not None:
            from motionvla_jax.models.lora import enable_dropout

            enable_dropout(model, key)
        sums = batch_sums(model, micro, max_targets=max_targets, table=table)
        return sums["nll_sum"] / jnp.maximum(total, 1), sums

    grad_fn = jax.grad(micro_loss, has_aux=True)

    def step(trainable, rest, opt_state, step_index, batch: Batch, table):
        total = num_targets(batch)
        key = None if dropout_seed is None else jax.random.fold_in(jax.random.key(dropout_seed), step_index)
        if accum == 1:
            grads, sums = grad_fn(trainable, rest, batch, table, total, key)
        else:
            micros = split_micro(batch, accum)

            def body(carry, inputs):
                g_acc, s_acc = carry
                micro, index = inputs
                g, s = grad_fn(trainable, rest, micro, table, total,
                               None if key is None else jax.random.fold_in(key, index))
                return (jax.tree.map(jnp.add, g_acc, g), jax.tree.map(jnp.add, s_acc, s)), None

            zeros_g = jax.tree.map(lambda x: jnp.zeros(x.shape, jnp.float32), trainable)
            zeros_s = {k: jnp.zeros((), jnp.float32) for k in _SUMMED}
            (grads, sums), _ = jax.lax.scan(body, (zeros_g, zeros_s), (micros, jnp.arange(accum, dtype=jnp.int32)))
        grads = jax.tree.map(lambda g, p: g.astype(p.dtype), grads, trainable)
        updates, opt_state = tx.update(grads, opt_state, trainable)
        trainable = optax.apply_updates(trainable, updates)
        metrics = finish_metrics(sums)
        metrics["grad_norm"] = optax.global_norm(grads)
        metrics["lr"] = jnp.asarray(schedule(step_index), jnp.float32)
        return trainable, opt_state, metrics

    return step


def make_eval_step(parts: Parts, *, max_targets: int | None) -> Callable:
    """``(trainable, rest, batch, table) -> summed metrics`` of one batch, no gradients."""

    def step(trainable, rest, batch: Batch, table):
        return batch_sums(parts.merge(trainable, rest), batch, max_targets=max_targets, table=table)

    return step
