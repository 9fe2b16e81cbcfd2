"""The training loop: config -> mesh -> data -> sharded params -> jitted steps -> metrics and checkpoints.

``train(config, workdir)`` is the whole run, the same on one CPU and on a pod (every process calls it). A workdir
that holds checkpoints resumes from the newest usable one, data iterator included, so the same command continues
the same curve (with a larger ``--steps`` too, under a constant schedule; a cosine schedule is stretched to the new
length). SIGTERM (preemption) finishes the current step, saves and returns.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import signal
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax.sharding import NamedSharding, PartitionSpec

from motionvla_jax.train import checkpoint as ckpt
from motionvla_jax.train import state as st
from motionvla_jax.train.metrics import METRICS_FILE
from motionvla_jax.train.config import (MESH_AXES, TrainConfig, TrainConfigError, data_config,  # noqa: F401
                                        validate_runtime)
from motionvla_jax.train.step import finish_metrics, make_eval_step, make_train_step, statistics_table
from motionvla_jax.train.workdir import CONFIG_FILE

logger = logging.getLogger(__name__)


class IntervalMeans:
    """The logged metrics: each one's mean over the steps of the logging interval (openpi's habit), summed on the
    device so logging stays one transfer; ``lr`` is the last step's (the schedule at the logged step)."""

    LAST = ("lr",)

    def __init__(self):
        self.sums, self.count = None, 0

    def add(self, metrics: dict) -> None:
        self.sums = dict(metrics) if self.sums is None else {k: self.sums[k] + v if k not in self.LAST else v
                                                             for k, v in metrics.items()}
        self.count += 1

    def means(self) -> dict[str, float]:
        values = {k: float(v) if k in self.LAST else float(v) / self.count
                  for k, v in jax.device_get(self.sums).items()}
        self.sums, self.count = None, 0
        return values


class TargetsDroppedError(TrainConfigError):
    """A batch had more loss targets per row than ``max_targets``: training on it would be silently wrong."""


def check_targets(batch, max_targets: int | None, step: int, stage: str) -> None:
    """Refuses a host batch with a row of more loss targets than ``max_targets`` before the step that would
    truncate its loss (counted as the step counts them: ``loss_mask[:, 1:]`` within each row's length)."""
    if max_targets is None:
        return
    mask = np.asarray(batch.loss_mask)[:, 1:] & (np.arange(1, batch.loss_mask.shape[1])[None, :]
                                                 < np.asarray(batch.lengths)[:, None])
    counts = mask.sum(1)
    if counts.max(initial=0) > max_targets:
        row = int(np.argmax(counts))
        raise TargetsDroppedError(
            f"max_targets: the batch of step {step + 1} has a row (#{row} of this host's) with {int(counts[row])} "
            f"loss targets, more than max_targets={max_targets} (prompts of data.stage={stage!r} are longer); "
            f"refused before training on a truncated loss; raise --max-targets")


@dataclasses.dataclass(frozen=True)
class TrainResult:
    workdir: str
    step: int
    metrics_path: str
    preempted: bool = False


class _Preemption:
    """SIGTERM sets a flag; the loop saves at the next step boundary (all processes agree on the step)."""

    def __init__(self):
        self.requested = False
        self._previous = None

    def __enter__(self):
        with contextlib.suppress(ValueError):  # not the main thread: no handler, no preemption saves
            self._previous = signal.signal(signal.SIGTERM, self._handle)
        return self

    def _handle(self, signum, frame):
        self.requested = True

    def __exit__(self, *exc):
        if self._previous is not None:
            signal.signal(signal.SIGTERM, self._previous)

    def agreed(self, *, at_sync_point: bool) -> bool:
        """Whether to save and stop now. One process decides alone at any step; several agree by a collective at
        steps every process reaches together (logged steps), since the signal reaches hosts at different steps."""
        if jax.process_count() == 1:
            return self.requested
        if not at_sync_point:
            return False
        from jax.experimental import multihost_utils

        return bool(np.max(multihost_utils.process_allgather(np.int32(self.requested))))


def build_mesh(config: TrainConfig):
    from motionvla_jax.parallel.mesh import make_mesh

    sizes = validate_runtime(config, num_devices=jax.device_count(), process_count=jax.process_count())
    return make_mesh(sizes, MESH_AXES)


def reuse_statistics(config: TrainConfig, workdir: Path) -> TrainConfig:
    """``config`` unchanged, or, with ``init.reuse_statistics``, the config the data pipelines of this run read:
    the base checkpoint's statistics of the named datasets (computed ones for the others) written to
    ``WORKDIR/dataset_statistics.process<i>.json`` and named by ``data.statistics_path``. Those statistics then
    normalize the actions, de-normalize the metrics and are stored in this run's checkpoints for the policy."""
    sources = config.init.statistics_sources(config.data.datasets)
    if not sources:
        return config
    from motionvla_jax.atomic import output_error
    from motionvla_jax.data import stats

    table = ckpt.base_statistics(config.init.checkpoint, sources)
    for name in config.data.datasets:
        if name not in table:
            table[name] = stats.dataset_statistics(name, config.data.data_dir, skip_bad_episodes=not config.data.strict)
    for name, base in sources.items():
        logger.info("statistics of %s: reused from %s's %s", name, config.init.checkpoint, base)
    path = workdir / f"dataset_statistics.process{jax.process_index()}.json"
    try:
        stats.save_dataset_statistics({name: table[name] for name in config.data.datasets}, path)
    except OSError as err:
        raise output_error(path, err) from None
    return config.replace(data=dataclasses.replace(config.data, statistics_path=str(path)),
                          init=dataclasses.replace(config.init, reuse_statistics=()))


def tokenizer_facts(config: TrainConfig) -> dict[str, Any]:
    from motionvla_jax.tokens import QWEN

    return {"kind": "qwen2.5", "path": config.data.tokenizer_path, "action_begin": config.model.action_begin,
            "num_action_tokens": config.model.num_action_tokens, "im_start": QWEN.im_start, "im_end": QWEN.im_end,
            "pad": QWEN.pad}


def _write_config(workdir: Path, config: TrainConfig) -> None:
    """``WORKDIR/config.json``; a resume's changes (only ``workdir.RESUMABLE`` fields get this far) are logged."""
    from motionvla_jax.atomic import write_text
    from motionvla_jax.train.workdir import changed_fields, resume_conflicts

    path = workdir / CONFIG_FILE
    if path.exists():
        try:
            old = TrainConfig.from_dict(json.loads(path.read_text()), source=str(path))
        except (ValueError, json.JSONDecodeError) as err:
            logger.warning("%s: unreadable (%s); it is replaced", path, err)
        else:
            changed = changed_fields(old.to_dict(), config.to_dict())
            conflicts = resume_conflicts(old.to_dict(), config.to_dict())
            if conflicts:  # only a workdir without checkpoints or metrics gets here (workdir.check_resume)
                logger.warning("%s: replaced by a fresh start of another config (it differs in %s; the workdir held "
                               "no checkpoint or metrics of the old one)", path, ", ".join(conflicts[:12]))
            elif changed:
                logger.info("%s: this run changes %s", path, ", ".join(changed[:12]))
    write_text(path, json.dumps(config.to_dict(), indent=2) + "\n")


def _claim_workdir(workdir: Path, config: TrainConfig):
    """``workdir.claim`` on process 0 (lock, resume check), its refusal raised on every process of the job: the
    others would otherwise wait in a collective for a process 0 that has stopped."""
    from motionvla_jax.train import workdir as wd

    error, held = None, wd.Claim(None)
    try:
        held = wd.claim(workdir, config, process_index=jax.process_index())
    except (ValueError, OSError) as err:  # TrainConfigError and the output / config-reading errors
        error = err
    if jax.process_count() > 1:
        text = _text_from_process_0(str(error) if error is not None else "")
        if text and error is None:
            error = TrainConfigError(f"process 0 refused the workdir: {text}")
    if error is not None:
        held.release()
        raise error
    return held


def _text_from_process_0(text: str, size: int = 2048) -> str:
    """Process 0's ``text`` on every process (a fixed-size byte buffer through a collective)."""
    from jax.experimental import multihost_utils

    buffer = np.zeros(size, np.uint8)
    data = text.encode()[:size]
    buffer[:len(data)] = np.frombuffer(data, np.uint8)
    out = np.asarray(multihost_utils.broadcast_one_to_all(buffer))
    return bytes(out[out != 0].astype(np.uint8)).decode(errors="replace")


def _set_aside_damaged(mgr, restored: int, workdir: Path) -> None:
    """After a restore fell back past damaged newer steps: move them aside (process 0), so this run saves those
    steps again; every process reloads its manager after the move."""
    if not any(s > restored for s in mgr.all_steps()):
        return
    if jax.process_index() == 0:
        ckpt.set_aside_damaged(mgr, restored)
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(f"damaged checkpoints of {workdir} set aside")
        if jax.process_index() != 0:
            mgr.reload()


def init_params(config: TrainConfig, parts: st.Parts, shardings: tuple[dict, dict]) -> tuple[dict, dict]:
    """Trainable and other params per ``config.init``, created directly with their shardings."""
    init = config.init

    def fresh():
        return st.split_model(st.build_model(config, init.seed), config)

    trainable, rest = jax.jit(fresh, out_shardings=shardings)()
    if init.kind == "hf":
        trainable, rest = _load_hf(config, parts, trainable, rest, shardings)
    elif init.kind == "checkpoint" and config.lora.enabled:  # the base from the checkpoint, fresh adapters
        rest = _restore_params(config, st.abstract_tree(nnx.to_pure_dict(parts.rest), shardings[1]))
    elif init.kind == "checkpoint":
        full = _restore_params(config, params_target(parts, shardings))
        trainable, rest = _split_like(full, nnx.to_pure_dict(parts.trainable), nnx.to_pure_dict(parts.rest))
    return trainable, rest


def _load_hf(config, parts, trainable, rest, shardings):
    from motionvla_jax import convert
    from motionvla_jax.models.vla import load_parts

    model = parts.merge(trainable, rest)
    loaded = {}
    for part, kind, directory in (("llm", "qwen2", config.init.llm_dir), ("dino", "dinov2", config.init.dino_dir),
                                  ("siglip", "siglip", config.init.siglip_dir)):
        if directory:
            kwargs = {} if part == "llm" else {"image_size": config.model.dino.image_size}
            loaded[part] = convert.kind_module(kind).import_hf(directory, **kwargs)
            logger.info("init: %s from %s", part, directory)
    load_parts(model, **loaded)
    trainable, rest = st.split_model(model, config)
    return jax.device_put(trainable, shardings[0]), jax.device_put(rest, shardings[1])


def _restore_params(config, target: dict) -> dict:
    """The ``params`` item of another run (stage 1 for stage 2, or a LoRA run's base) restored into ``target``:
    every parameter must match this model's shapes (dtypes are cast to the target's)."""
    workdir, step = ckpt.locate(Path(config.init.checkpoint), None)
    with ckpt.manager(workdir, read_only=True) as mgr:
        step, restored = ckpt.restore(mgr, params_target=target, state_target=None, step=step)
    logger.info("init: params of %s step %d (optimizer starts fresh)", workdir, step)
    return restored[ckpt.PARAMS]


def params_target(parts: st.Parts, shardings: tuple[dict, dict]) -> dict:
    """The abstract full params tree (trainable and the rest) with shardings: what a ``params`` item restores into."""
    return _merge_dicts(st.abstract_tree(nnx.to_pure_dict(parts.trainable), shardings[0]),
                        st.abstract_tree(nnx.to_pure_dict(parts.rest), shardings[1]))


def _merge_dicts(a: dict, b: dict) -> dict:
    out = dict(a)
    for key, value in b.items():
        out[key] = _merge_dicts(out[key], value) if key in out and isinstance(value, dict) else value
    return out


def _split_like(full: dict, first: dict, second: dict) -> tuple[dict, dict]:
    def take(tree, shape):
        return {k: take(tree[k], v) if isinstance(v, dict) else tree[k] for k, v in shape.items()}
    return take(full, first), take(full, second)


def _same_step_everywhere(step: int, workdir: Path) -> None:
    """Every process must resume from the same step (one may have fallen back past a step others could read)."""
    if jax.process_count() == 1:
        return
    from jax.experimental import multihost_utils

    steps = np.asarray(multihost_utils.process_allgather(np.int32(step))).reshape(-1)
    if len(set(steps.tolist())) > 1:
        raise ckpt.CheckpointError(f"{workdir}: processes restored different steps {steps.tolist()} (a checkpoint "
                                   f"is readable on some hosts only); fix or remove the newer step directories")


class Trainer:
    """Everything compiled and placed for one config on one mesh; ``train`` drives it."""

    def __init__(self, config: TrainConfig, mesh, num_datasets: int):
        self.config = config
        self.mesh = mesh
        self.parts = st.abstract_parts(config)  # outside jax.set_mesh: logical names are not mesh axes
        self.shardings = (st.pure_shardings(self.parts.trainable, mesh), st.pure_shardings(self.parts.rest, mesh))
        self.abstract = (nnx.to_pure_dict(self.parts.trainable), nnx.to_pure_dict(self.parts.rest))
        self.tx = st.optimizer(config)
        self.opt_shardings = st.opt_state_shardings(self.tx, self.abstract[0], self.shardings[0], mesh)
        self.replicated = NamedSharding(mesh, PartitionSpec())
        self.accum = config.grad_accum(mesh.shape['data'] * mesh.shape['fsdp'])
        self.lora = config.lora.enabled  # trainable = the adapters; the params item holds the merged model
        self.num_datasets = num_datasets
        self.table = None  # per-dataset de-normalization arrays; set_statistics fills it
        from motionvla_jax.data.sharding import batch_spec

        self.batch_sharding = NamedSharding(mesh, batch_spec(mesh))
        dropout_seed = config.init.seed if self.lora and config.lora.dropout > 0 else None
        step = make_train_step(self.parts, self.tx, accum=self.accum, max_targets=config.max_targets,
                               schedule=st.learning_rate(config.optim, config.steps), dropout_seed=dropout_seed)
        table_sharding = {"q01": self.replicated, "q99": self.replicated, "mask": self.replicated}
        self.step_fn = jax.jit(
            step,
            in_shardings=(self.shardings[0], self.shardings[1], self.opt_shardings, self.replicated,
                          self.batch_sharding, table_sharding),
            out_shardings=(self.shardings[0], self.opt_shardings, self.replicated),
            donate_argnums=(0, 2),
        )
        self.eval_fn = jax.jit(make_eval_step(self.parts, max_targets=config.max_targets),
                               in_shardings=(self.shardings[0], self.shardings[1], self.batch_sharding,
                                             table_sharding), out_shardings=self.replicated)
        # LoRA: the inference params (base with the adapters merged) have the base's structure, i.e. rest's
        self.merge_fn = jax.jit(self.parts.merged_params, in_shardings=self.shardings,
                                out_shardings=self.shardings[1]) if self.lora else None

    def set_statistics(self, statistics: list[dict]) -> None:
        """The action statistics of each dataset of the mixture, in its order (batch.dataset_index)."""
        if len(statistics) != self.num_datasets:
            raise ValueError(f"{len(statistics)} statistics for {self.num_datasets} datasets")
        self.table = {k: jax.device_put(v, self.replicated) for k, v in statistics_table(statistics).items()}

    def abstract_batch(self):
        """ShapeDtypeStructs of one global batch (for AOT lowering)."""
        from motionvla_jax.batch import Batch

        b, length, image = self.config.batch_size, self.config.data.seq_len, self.config.data.image_size
        shapes = dict(images=((b, image, image, 3), jnp.uint8), tokens=((b, length), jnp.int32),
                      lengths=((b,), jnp.int32), loss_mask=((b, length), jnp.bool_), actions=((b, 7), jnp.float32),
                      motion_codes=((b, 6), jnp.int8), dataset_index=((b,), jnp.int32))
        if self.config.model.wrist_camera:  # the optional inputs (batch.py), where the model takes them
            shapes["wrist_images"] = shapes["images"]
        if self.config.model.state_dim:
            shapes["state"] = ((b, self.config.model.state_dim), jnp.float32)
        return Batch(**{k: jax.ShapeDtypeStruct(s, d, sharding=self.batch_sharding) for k, (s, d) in shapes.items()})

    def abstract_args(self):
        """Abstract arguments of ``step_fn``: what AOT compilation lowers against, nothing allocated."""
        table = {k: jax.ShapeDtypeStruct((self.num_datasets, 7), jnp.bool_ if k == "mask" else jnp.float32,
                                         sharding=self.replicated) for k in ("q01", "q99", "mask")}
        state = self.state_target()
        return (st.abstract_tree(self.abstract[0], self.shardings[0]),
                st.abstract_tree(self.abstract[1], self.shardings[1]), state["opt_state"],
                jax.ShapeDtypeStruct((), jnp.int32, sharding=self.replicated), self.abstract_batch(), table)

    def init_opt_state(self, trainable: dict) -> Any:
        return jax.jit(self.tx.init, out_shardings=self.opt_shardings)(trainable)

    def state_target(self) -> dict:
        abstract_opt = jax.eval_shape(self.tx.init, self.abstract[0])
        target = {"opt_state": st.abstract_tree(abstract_opt, self.opt_shardings),
                  "step": jax.ShapeDtypeStruct((), jnp.int32, sharding=self.replicated)}
        if self.lora:
            target["adapters"] = st.abstract_tree(self.abstract[0], self.shardings[0])
        return target

    def checkpoint_items(self, trainable: dict, rest: dict, opt_state: Any, step: int) -> tuple[dict, dict]:
        """``(params, state)`` items of a save: all params and the optimizer state, or for LoRA the merged params
        and the adapters with their optimizer state."""
        state = {"opt_state": opt_state, "step": jnp.asarray(step, jnp.int32)}
        if not self.lora:
            return _merge_dicts(trainable, rest), state
        return self.merge_fn(trainable, rest), {**state, "adapters": trainable}

    def params_target(self) -> dict:
        return params_target(self.parts, self.shardings)

    def split_params(self, full: dict) -> tuple[dict, dict]:
        return _split_like(full, self.abstract[0], self.abstract[1])


def train(config: TrainConfig, workdir: str) -> TrainResult:
    """Runs (or resumes) ``config`` in ``workdir`` to ``config.steps``; every process of the job calls this.

    The workdir is locked for the run (a second job on it is refused, ``train.workdir``) and a workdir holding a
    run of another config is refused before anything is written."""
    if "://" in str(workdir):
        raise TrainConfigError(f"--workdir {workdir}: object-store URIs are not supported yet; use a directory every "
                               f"process sees (NFS, a mounted bucket)")
    workdir_path = Path(workdir).absolute()
    mesh = build_mesh(config)  # validates the config against this machine before anything compiles
    held = _claim_workdir(workdir_path, config)
    try:
        return _train(config, workdir_path, mesh)
    finally:
        held.release()


def _train(config: TrainConfig, workdir_path: Path, mesh) -> TrainResult:
    """``train`` in a claimed workdir."""
    from motionvla_jax.data.llava import open_pipeline
    from motionvla_jax.data.sharding import to_global
    from motionvla_jax.train.metrics import MetricsWriter, StepTimer
    from motionvla_jax.train.evaluate import HeldOutEvaluator

    if jax.process_index() == 0:
        from motionvla_jax.atomic import output_error

        try:
            _write_config(workdir_path, config)
        except OSError as err:
            raise output_error(workdir_path, err) from None

    data_run = reuse_statistics(config, workdir_path)  # the config whose data pipelines this run reads
    pipeline = open_pipeline(data_config(data_run), config.vlm)  # robot episodes, or the VLM stage's conversations
    statistics = pipeline.statistics
    trainer_stats = [statistics[name]["action"] for name in pipeline.datasets]
    evaluator = HeldOutEvaluator(data_run, pipeline.datasets) if config.eval.every else None

    trainer = Trainer(config, mesh, len(trainer_stats))
    trainer.set_statistics(trainer_stats)
    if jax.process_index() == 0:  # weights the rules wanted sharded that the mesh cannot shard (parallel.rules)
        from motionvla_jax.parallel.rules import replication_report

        for item in replication_report(trainer.parts.trainable, mesh) + replication_report(trainer.parts.rest, mesh):
            logger.warning("sharding: %s", item.line())
    iterator = iter(pipeline)
    mgr = ckpt.manager(workdir_path, keep=config.checkpoint.keep, async_save=config.checkpoint.async_save)
    from motionvla_jax.train import data_facts

    observation = None if config.vlm.enabled else data_facts.record(  # conversations have no camera to record
        config, {r.name: r.spec for r in pipeline.resolved})
    assets = ckpt.assets_dict(config, statistics, tokenizer_facts(config), observation)
    start = 0
    if mgr.latest_step() is not None:
        start, restored = ckpt.restore(mgr, params_target=None if trainer.lora else trainer.params_target(),
                                       state_target=trainer.state_target(), iterator=iterator)
        _same_step_everywhere(start, workdir_path)
        _set_aside_damaged(mgr, start, workdir_path)
        if trainer.lora:  # the frozen base from init again, the trained adapters from the state item
            _, rest = init_params(config, trainer.parts, trainer.shardings)
            trainable = restored[ckpt.STATE]["adapters"]
        else:
            trainable, rest = trainer.split_params(restored[ckpt.PARAMS])
        opt_state = restored[ckpt.STATE]["opt_state"]
        logger.info("resumed %s at step %d", workdir_path, start)
    else:
        trainable, rest = init_params(config, trainer.parts, trainer.shardings)
        opt_state = trainer.init_opt_state(trainable)

    writer = MetricsWriter(workdir_path, config, process_index=jax.process_index())
    timer = StepTimer(config, trainer.mesh)  # measures a CPU's matmul peak: outside the job's mesh context
    with jax.set_mesh(mesh):  # activation constraints (parallel.rules.constrain) read the mesh from here
        dropped = jnp.zeros((), jnp.float32)
        interval = IntervalMeans()
        step = start
        preempted = False
        with _Preemption() as preemption, writer.progress(start, config.steps) as bar:
            try:
                while step < config.steps:
                    with timer.waiting():
                        host_batch = next(iterator)
                        check_targets(host_batch, config.max_targets, step, config.stage)
                        batch = to_global(host_batch, mesh)
                    trainable, opt_state, metrics = trainer.step_fn(
                        trainable, rest, opt_state, jnp.asarray(step, jnp.int32), batch, trainer.table)
                    dropped = dropped + metrics["dropped_targets"]
                    interval.add(metrics)
                    step += 1
                    timer.stepped()
                    last = step == config.steps
                    if step % config.log.every == 0 or last:
                        values = interval.means()  # each metric's mean over the steps since the last log
                        if float(dropped) > 0:
                            raise TargetsDroppedError(
                                f"max_targets: by step {step}, {int(float(dropped))} loss targets fell beyond "
                                f"max_targets={config.max_targets} in a row (prompts of data.stage="
                                f"{config.stage!r} have more); raise --max-targets")
                        values.update(timer.report(step))
                        values["skips"] = iterator.skips.total()
                        writer.log(step, values)
                        bar.update(step - bar.n)
                        bar.set_postfix(loss=f"{values['loss']:.3f}", refresh=False)
                    if evaluator is not None and (step % config.eval.every == 0 or last):
                        writer.log(step, dict(evaluator.run(trainer, trainable, rest)), eval_row=True)
                    preempt = preemption.agreed(at_sync_point=step % config.log.every == 0 or last)
                    if step % config.checkpoint.every == 0 or last or preempt:
                        params, state = trainer.checkpoint_items(trainable, rest, opt_state, step)
                        ckpt.save(mgr, step, params=params, state=state, assets=assets, iterator=iterator, force=True)
                    if preempt and not last:
                        preempted = True
                        logger.warning("SIGTERM: saved step %d in %s; the same command resumes", step, workdir_path)
                        break
            finally:
                mgr.wait_until_finished()
                mgr.close()
                writer.close()
    return TrainResult(workdir=str(workdir_path), step=step, metrics_path=str(workdir_path / METRICS_FILE),
                       preempted=preempted)
