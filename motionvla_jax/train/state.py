"""The train state as plain pytrees: the model split into trainable params and the rest, plus optax state.

Training works on pure dicts (``nnx.to_pure_dict``) so that optax, orbax, ``jax.jit`` shardings and checkpoints
all see the same simple trees; ``Parts.merge`` puts a model back together inside a jitted function. Which
parameters train is decided here once (``VLAConfig.freeze`` and ``OptimConfig.freeze`` path patterns; with
``TrainConfig.lora`` the LoRA adapters only, over a frozen base that is everything else).
"""

from __future__ import annotations

import dataclasses
import re
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from motionvla_jax.models.vla import VLA, VLAConfig, frozen_filter
from motionvla_jax.parallel.rules import DEFAULT_RULES, Rules, state_partition_specs
from motionvla_jax.train.config import OptimConfig, TrainConfig


def path_name(path: tuple) -> str:
    return ".".join(str(p) for p in path)


def build_model(config: TrainConfig, seed: int) -> VLA:
    """``VLA(config.model)`` with its LoRA adapters when ``config.lora.enabled`` (adapters seeded apart from the base)."""
    model = VLA(config.model, rngs=nnx.Rngs(seed))
    if config.lora.enabled:
        from motionvla_jax.models import lora
        from motionvla_jax.models.config_base import DTYPES

        cfg = config.lora
        lora.attach(model, rank=cfg.rank, alpha=cfg.alpha, dropout=cfg.dropout, modules=cfg.modules,
                    param_dtype=DTYPES[cfg.param_dtype], rngs=nnx.Rngs(jax.random.fold_in(jax.random.key(seed), 1)))
    return model


def trainable_predicate(model_config: VLAConfig, optim: OptimConfig, *, lora: bool = False):
    """nnx filter (path, value) -> bool of the parameters that get gradients: with ``lora`` the adapters only."""
    if lora:
        from motionvla_jax.models.lora import is_adapter

        return is_adapter
    patterns = [re.compile(p) for p in optim.freeze]
    frozen_by_model = nnx.filterlib.to_predicate(frozen_filter(model_config))

    def trainable(path, value) -> bool:
        if not isinstance(value, nnx.Param) or frozen_by_model(path, value):
            return False
        name = path_name(path)
        return not any(p.search(name) for p in patterns)

    return trainable


@dataclasses.dataclass(frozen=True)
class Parts:
    """How a model splits: ``graphdef`` plus abstract nnx states of the trainable params and of everything else."""

    graphdef: Any
    trainable: nnx.State  # abstract (ShapeDtypeStruct leaves)
    rest: nnx.State

    def merge(self, trainable: dict, rest: dict) -> VLA:
        """A model from pure-dict trees (works under jit)."""
        t = jax.tree.map(lambda x: x, self.trainable)
        r = jax.tree.map(lambda x: x, self.rest)
        nnx.replace_by_pure_dict(t, trainable)
        nnx.replace_by_pure_dict(r, rest)
        return nnx.merge(self.graphdef, t, r)


    def merged_params(self, trainable: dict, rest: dict) -> dict:
        """The params of the model that inference builds: with LoRA adapters, the base params with every adapter
        folded into its kernel (``models.lora.merge_into``), shaped like ``rest``; otherwise trainable and rest."""
        from motionvla_jax.models import lora

        model = lora.merge_into(self.merge(trainable, rest))
        return nnx.to_pure_dict(nnx.state(model))


def abstract_parts(config: TrainConfig) -> Parts:
    """The split of the run's model (``build_model``) without allocating it."""
    abstract = nnx.eval_shape(lambda: build_model(config, 0))
    graphdef, trainable, rest = nnx.split(abstract, _predicate(config), ...)
    return Parts(graphdef, trainable, rest)


def _predicate(config: TrainConfig):
    return trainable_predicate(config.model, config.optim, lora=config.lora.enabled)


def split_model(model: VLA, config: TrainConfig) -> tuple[dict, dict]:
    """Concrete ``(trainable, rest)`` pure dicts of a built model."""
    _, trainable, rest = nnx.split(model, _predicate(config), ...)
    return nnx.to_pure_dict(trainable), nnx.to_pure_dict(rest)


def pure_shardings(state: nnx.State, mesh: Mesh, rules: Rules = DEFAULT_RULES) -> dict:
    """NamedShardings of an (abstract) nnx state from its logical axis names, as a pure dict."""
    specs = state_partition_specs(state, mesh, rules)
    pure = nnx.to_pure_dict(specs)
    return jax.tree.map(lambda p: NamedSharding(mesh, p), pure, is_leaf=lambda x: isinstance(x, PartitionSpec))


def learning_rate(optim: OptimConfig, steps: int) -> optax.Schedule:
    """Linear warmup from 0, then constant or cosine decay to ``lr * min_lr_ratio`` at ``steps``."""
    if optim.schedule == "cosine":
        return optax.warmup_cosine_decay_schedule(
            0.0, optim.lr, warmup_steps=optim.warmup_steps, decay_steps=max(steps, optim.warmup_steps + 1),
            end_value=optim.lr * optim.min_lr_ratio)
    if optim.warmup_steps == 0:
        return optax.constant_schedule(optim.lr)
    return optax.join_schedules([optax.linear_schedule(0.0, optim.lr, optim.warmup_steps),
                                 optax.constant_schedule(optim.lr)], [optim.warmup_steps])


def optimizer(config: TrainConfig) -> optax.GradientTransformation:
    """AdamW (fp32 moments over fp32 master weights) after global-norm clipping."""
    optim = config.optim
    chain = [] if optim.clip_norm is None else [optax.clip_by_global_norm(optim.clip_norm)]
    chain.append(optax.adamw(learning_rate(optim, config.steps), b1=optim.b1, b2=optim.b2, eps=optim.eps,
                             weight_decay=optim.weight_decay))
    return optax.chain(*chain)


def opt_state_shardings(tx: optax.GradientTransformation, abstract_params: dict, param_shardings: dict,
                        mesh: Mesh) -> Any:
    """Shardings of the optimizer state: moments like their parameters, scalars (counts) replicated."""
    abstract_state = jax.eval_shape(tx.init, abstract_params)
    replicated = NamedSharding(mesh, PartitionSpec())
    return optax.tree_map_params(tx, lambda _, sharding: sharding, abstract_state, param_shardings,
                                 transform_non_params=lambda _: replicated)


def count(tree: Any) -> int:
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(tree)))


def abstract_tree(tree: Any, shardings: Any) -> Any:
    """ShapeDtypeStructs with shardings, for AOT lowering and orbax restore targets."""
    return jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), tree, shardings)

