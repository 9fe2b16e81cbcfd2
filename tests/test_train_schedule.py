"""The learning rate: linear warmup from 0, then constant or cosine decay, against a plain per-step formula, and
the optimizer the train step uses really moves the weights by it (AdamW's first moments of a constant gradient
are exactly +-1, so each update is the step's learning rate); the logged metrics are the means over the logging
interval."""

import math

import jax.numpy as jnp
import numpy as np
import optax
import pytest

from motionvla_jax.train import presets
from motionvla_jax.train.config import OptimConfig
from motionvla_jax.train.state import learning_rate, optimizer


def reference(optim: OptimConfig, steps: int, t: int) -> float:
    warm = optim.warmup_steps
    if t < warm:
        return optim.lr * t / warm
    if optim.schedule == "constant":
        return optim.lr
    end = optim.lr * optim.min_lr_ratio
    progress = min((t - warm) / max(steps - warm, 1), 1.0)
    return end + (optim.lr - end) * 0.5 * (1 + math.cos(math.pi * progress))


@pytest.mark.parametrize("optim", [OptimConfig(lr=1e-3, warmup_steps=4),
                                   OptimConfig(lr=1e-3, warmup_steps=0),
                                   OptimConfig(lr=2e-3, warmup_steps=3, schedule="cosine", min_lr_ratio=0.1),
                                   OptimConfig(lr=2e-3, warmup_steps=0, schedule="cosine")])
def test_schedule_matches_the_per_step_formula(optim):
    steps = 12
    schedule = learning_rate(optim, steps)
    got = [float(schedule(t)) for t in range(steps + 3)]
    want = [reference(optim, steps, t) for t in range(steps + 3)]
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-9)
    if optim.warmup_steps:
        assert got[0] == 0.0 and got[optim.warmup_steps] == pytest.approx(optim.lr)


def test_the_train_optimizer_applies_the_warmup_to_each_update():
    base = presets.get("tiny-finetune-libero_spatial")
    config = base.replace(steps=10, optim=OptimConfig(lr=1e-2, warmup_steps=5, clip_norm=None))
    tx = optimizer(config)
    params = {"w": jnp.zeros((3,), jnp.float32)}
    state = tx.init(params)
    grads = {"w": jnp.asarray([0.5, -2.0, 1.0], jnp.float32)}
    for t in range(8):
        updates, state = tx.update(grads, state, params)
        params = optax.apply_updates(params, updates)
        want = reference(config.optim, config.steps, t)
        np.testing.assert_allclose(np.asarray(updates["w"]), -want * np.sign(np.asarray(grads["w"])), rtol=1e-4,
                                   atol=1e-9)
    # the presets' own warmup: the paper-size pretraining warms up over 500 steps, the tiny ones over 1
    assert float(learning_rate(presets.get("0.5b-pretrain-oxe7").optim, 50_000)(250)) == pytest.approx(1e-5)
    assert float(learning_rate(presets.get("tiny-pretrain-oxe7").optim, 20)(0)) == 0.0


def test_logged_metrics_are_the_means_over_the_logging_interval():
    from motionvla_jax.train.loop import IntervalMeans

    interval = IntervalMeans()
    steps = [{"loss": 3.0, "motion_accuracy": 0.25, "lr": 1e-4}, {"loss": 2.0, "motion_accuracy": 0.5, "lr": 2e-4},
             {"loss": 1.0, "motion_accuracy": 1.0, "lr": 3e-4}]
    for metrics in steps:
        interval.add({k: jnp.asarray(v, jnp.float32) for k, v in metrics.items()})
    logged = interval.means()
    assert logged["loss"] == pytest.approx(2.0) and logged["motion_accuracy"] == pytest.approx(1.75 / 3)
    assert logged["lr"] == pytest.approx(3e-4)  # the schedule at the logged step, not a mean
    interval.add({"loss": jnp.asarray(5.0), "motion_accuracy": jnp.asarray(0.0), "lr": jnp.asarray(4e-4)})
    assert interval.means()["loss"] == pytest.approx(5.0)  # a new interval starts after each log
