"""Checkpoints of a training run with orbax's ``CheckpointManager``, and loading one for inference.

One step directory ``WORKDIR/checkpoints/STEP`` holds four items:

* ``params``: every model parameter as a pure dict (what inference loads; nothing else is needed); a LoRA run
  stores its base with the adapters merged into the kernels, so it loads like any other run;
* ``state``: the optimizer state and the step (resuming also restores ``params``); a LoRA run's state also holds
  its ``adapters`` (its only trained params; its frozen base is rebuilt from ``init`` on resume);
* ``assets``: JSON with the resolved ``TrainConfig``, every dataset's statistics in the OpenVLA
  ``dataset_statistics.json`` shape, the tokenizer facts and what each dataset's frames looked like
  (``observation``, ``train.data_facts``: camera, stored size, JPEG quality; the policy server's metadata);
* ``data``: the grain iterator state of every process (one JSON file per process).

Saves are asynchronous and atomic (orbax writes a temporary directory and renames it when every item is done), so a
kill mid-save leaves the previous checkpoint as the latest. A latest checkpoint that fails to restore is reported and
the one before it is used. Restores take their shardings from the caller's abstract targets, so a run can resume on
a different mesh or device count.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import orbax.checkpoint as ocp
from flax import nnx

from motionvla_jax.models.vla import VLA
from motionvla_jax.train.config import TrainConfig

logger = logging.getLogger(__name__)

PARAMS, STATE, ASSETS, DATA = "params", "state", "assets", "data"
CHECKPOINTS = "checkpoints"


class CheckpointError(ValueError):
    """A checkpoint path that holds no usable checkpoint; the message names the path."""


def checkpoint_dir(workdir: str | os.PathLike) -> Path:
    return Path(workdir) / CHECKPOINTS


def manager(workdir: str | os.PathLike, *, keep: int = 3, async_save: bool = True,
            read_only: bool = False) -> ocp.CheckpointManager:
    directory = checkpoint_dir(workdir).absolute()
    options = ocp.CheckpointManagerOptions(max_to_keep=keep, enable_async_checkpointing=async_save,
                                           create=not read_only, read_only=read_only)
    return ocp.CheckpointManager(directory, options=options)


def assets_dict(config: TrainConfig, statistics: Mapping[str, Any], tokenizer: Mapping[str, Any],
                observation: Mapping[str, Any] | None = None) -> dict:
    out = {"config": config.to_dict(), "dataset_statistics": dict(statistics), "tokenizer": dict(tokenizer)}
    if observation is not None:
        out["observation"] = dict(observation)
    return out


def save(mgr: ocp.CheckpointManager, step: int, *, params: dict, state: dict, assets: dict,
         iterator=None, force: bool = False) -> bool:
    """Starts an (asynchronous) save of every item at ``step``; returns whether orbax saved."""
    from motionvla_jax.data import checkpoint as data_checkpoint

    items = {PARAMS: ocp.args.StandardSave(params), STATE: ocp.args.StandardSave(state),
             ASSETS: ocp.args.JsonSave(assets)}
    if iterator is not None:
        items[DATA] = data_checkpoint.save_args(iterator)
    return mgr.save(step, args=ocp.args.Composite(**items), force=force)


def restore(mgr: ocp.CheckpointManager, *, params_target: Any, state_target: Any | None, iterator=None,
            step: int | None = None) -> tuple[int, dict]:
    """Restores the newest usable step (or ``step``): ``(step, {"params", "state", "assets"})``.

    ``params_target`` or ``state_target`` None leaves that item unread (None in the result). Targets are abstract trees (``jax.ShapeDtypeStruct`` with shardings); the iterator, when given, is restored in
    place. A damaged latest step is logged and the one before it tried, down to the oldest.
    """
    from motionvla_jax.data import checkpoint as data_checkpoint

    def attempt(candidate: int) -> dict:
        items = {ASSETS: ocp.args.JsonRestore()}
        if params_target is not None:  # a LoRA run resumes its adapters from `state` and its base from `init`
            items[PARAMS] = ocp.args.StandardRestore(params_target)
        if state_target is not None:
            items[STATE] = ocp.args.StandardRestore(state_target)
        if iterator is not None:
            items[DATA] = data_checkpoint.restore_args(iterator)
        restored = mgr.restore(candidate, args=ocp.args.Composite(**items))
        return {PARAMS: restored[PARAMS] if params_target is not None else None,
                STATE: restored[STATE] if state_target is not None else None, ASSETS: restored[ASSETS]}

    return newest_usable(mgr, step, attempt)


def newest_usable(mgr: ocp.CheckpointManager, step: int | None, attempt):
    """``(step, attempt(step))`` for ``step``, or else the newest step for which ``attempt`` succeeds; a step that
    fails is logged with its path and the error, and the one before it is tried."""
    steps = sorted(mgr.all_steps(), reverse=True) if step is None else [step]
    if not steps:
        raise CheckpointError(f"{mgr.directory}: no checkpoint to restore")
    from motionvla_jax.convert import drop_closed_loop_callbacks

    drop_closed_loop_callbacks()  # before the first attempt: a failed one's stray reads come back at once
    errors = []
    for candidate in steps:
        try:
            result = attempt(candidate)
        except Exception as err:  # orbax/tensorstore raise many types for damaged files; report and fall back
            first = str(err).splitlines()[0][:300] if str(err) else ""
            message = f"{mgr.directory}/{candidate}: checkpoint cannot be restored ({type(err).__name__}: {first})"
            logger.error("%s; trying an older one", message)
            errors.append(message)
            continue
        if errors:
            logger.warning("restored step %d after %d damaged newer checkpoint(s)", candidate, len(errors))
        return candidate, result
    raise CheckpointError("no checkpoint could be restored: " + "; ".join(errors))


DAMAGED_TAG = ".damaged-"


def set_aside_damaged(mgr: ocp.CheckpointManager, restored: int) -> list[tuple[int, Path]]:
    """Renames every step newer than ``restored`` (the ones a restore fell back past) to
    ``checkpoints/STEP.damaged-<UTC time>``, a name orbax does not read as a step, and reloads ``mgr``: the run can
    save those steps again instead of dying on ``Checkpoint for step N already exists``. Returns ``(step, new path)``
    per moved step, each logged in one line. Call on the primary process only; ``mgr.reload()`` on the others."""
    import time

    moved = []
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    for step in sorted(s for s in mgr.all_steps() if s > restored):
        source = Path(mgr.directory) / str(step)
        target = source.with_name(f"{step}{DAMAGED_TAG}{stamp}")
        os.rename(source, target)
        logger.warning("%s could not be restored: moved aside to %s (training goes on from step %d)", source, target,
                       restored)
        moved.append((step, target))
    mgr.reload()
    return moved


def newest_assets_config(workdir: str | os.PathLike) -> tuple[dict, str] | None:
    """``(config dict, file)`` from the ``assets`` item of the newest step directory that holds a readable one,
    read as plain JSON (no orbax restore), or None."""
    import json

    directory = checkpoint_dir(workdir)
    steps = sorted((int(p.name) for p in directory.iterdir() if p.name.isdigit()), reverse=True) \
        if directory.is_dir() else []
    for step in steps:
        path = directory / str(step) / ASSETS / "metadata"
        try:
            config = json.loads(path.read_text()).get("config")
        except (OSError, ValueError, AttributeError):
            continue
        if isinstance(config, dict):
            return config, str(path)
    return None


def base_statistics(path: str | os.PathLike, sources: Mapping[str, str]) -> dict[str, dict]:
    """``{dataset: statistics entry}`` taken from the ``assets`` of the checkpoint at ``path`` (a workdir's newest
    usable step, or a step directory): entry ``sources[dataset]`` of its ``dataset_statistics``. A name the base
    checkpoint has no statistics for is one ``CheckpointError`` naming it and the checkpoint."""
    workdir, step = locate(path, None)

    def attempt(candidate: int) -> dict:
        return mgr.restore(candidate, args=ocp.args.Composite(**{ASSETS: ocp.args.JsonRestore()}))[ASSETS]

    with manager(workdir, read_only=True) as mgr:
        found, assets = newest_usable(mgr, step, attempt)
    table = dict(assets.get("dataset_statistics") or {})
    where = checkpoint_dir(workdir) / str(found) / ASSETS
    out = {}
    for name, base in sources.items():
        if base not in table:
            raise CheckpointError(f"init.reuse_statistics: {where} has no statistics for dataset {base!r} (wanted for "
                                  f"{name!r}; it has {sorted(table)})")
        out[name] = table[base]
    return out


# --- inference ----------------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class InferenceCheckpoint:
    config: TrainConfig
    model: VLA
    statistics: dict[str, dict]  # {dataset: {"action": {...}}}, the dataset_statistics.json shape
    tokenizer: dict[str, Any]
    step: int
    path: str
    observation: dict[str, Any] = dataclasses.field(default_factory=dict)  # {dataset: facts}; {} before they were kept


def locate(path: str | os.PathLike, step: int | None) -> tuple[Path, int | None]:
    """``(workdir, step)`` from a workdir, its ``checkpoints`` directory or one step directory."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: no such checkpoint directory")
    if (path / PARAMS).is_dir() and path.name.isdigit():  # WORKDIR/checkpoints/STEP
        return path.parent.parent, int(path.name) if step is None else step
    if path.name == CHECKPOINTS:
        return path.parent, step
    if checkpoint_dir(path).is_dir():
        return path, step
    raise CheckpointError(f"{path}: not a training workdir or checkpoint step directory (no {CHECKPOINTS}/ and no "
                          f"{PARAMS}/ inside)")


def load_inference(path: str | os.PathLike, *, step: int | None = None, mesh=None) -> InferenceCheckpoint:
    """The trained model of a workdir (newest usable step) or a step directory, with its config and statistics.

    Only the ``params`` and ``assets`` items are read. Without ``mesh`` the params land on the default device. A
    newest step that cannot be read is logged and the one before it is used (unless a step was named).
    """
    workdir, step = locate(path, step)

    def attempt(candidate: int):
        assets = mgr.restore(candidate, args=ocp.args.Composite(**{ASSETS: ocp.args.JsonRestore()}))[ASSETS]
        config = TrainConfig.from_dict(assets["config"], source=f"{checkpoint_dir(workdir)}/{candidate}/{ASSETS}")
        graphdef, state, target = _inference_target(config, mesh)
        params = mgr.restore(candidate, args=ocp.args.Composite(**{PARAMS: ocp.args.StandardRestore(target)}))
        nnx.replace_by_pure_dict(state, params[PARAMS])
        return config, nnx.merge(graphdef, state), assets

    with manager(workdir, read_only=True) as mgr:
        found, (config, model, assets) = newest_usable(mgr, step, attempt)
    return InferenceCheckpoint(config=config, model=model, statistics=dict(assets["dataset_statistics"]),
                               tokenizer=dict(assets.get("tokenizer", {})), step=int(found),
                               path=str(checkpoint_dir(workdir) / str(found)),
                               observation=dict(assets.get("observation") or {}))


def _inference_target(config: TrainConfig, mesh):
    """``(graphdef, abstract state, restore target)`` of the config's model, on one device or sharded on ``mesh``."""
    abstract = nnx.eval_shape(lambda: VLA(config.model, rngs=nnx.Rngs(0)))
    graphdef, state = nnx.split(abstract)
    pure = nnx.to_pure_dict(state)
    if mesh is None:
        device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
        return graphdef, state, jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=device), pure)
    from motionvla_jax.train.state import abstract_tree, pure_shardings

    return graphdef, state, abstract_tree(pure, pure_shardings(state, mesh))
