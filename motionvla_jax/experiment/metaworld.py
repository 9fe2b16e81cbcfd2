"""The paper's experiment on one CPU: Meta-World demonstrations, two-stage training, closed-loop success per arm.

Arms (all start from the same random weights, ``init.seed``, and get the same stage-2 step budget):

* ``motion_pretrain``: stage 1 (motion-only, ``pretrain`` stage) on the *source* tasks, then stage 2 (motion +
  action, ``finetune``) on the *target* tasks, initialized from stage 1;
* ``from_scratch``: stage 2 on the target tasks only;
* ``action_only``: the paper's "w/o motion": action-only finetuning on the target tasks;
* ``raw_motion`` (optional): stage 1 on the fixed-threshold labels ("raw motion" row of the ablation), then the
  same stage 2 as ``motion_pretrain``.

Target tasks get few demonstrations and source tasks more, so the low-data effect the paper reports can show.
Every arm is evaluated in closed loop on the same fixed initial states per target task (``sim.evaluate``); one arm
can go through ``motionvla serve``'s websocket protocol and the published openpi client. Training goes through
the training room's ``train(config, workdir)`` with configs derived from its tiny presets; nothing is re-implemented
here. Every stage resumes: a rerun of the same command reuses the data, the finished runs and evaluations.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from motionvla_jax.experiment.config import (  # noqa: F401  (the runner's names, re-exported)
    ARM_LABELS, ARMS, BASELINE, HELDOUT_SEED, PRESETS, ExperimentConfig, ExperimentError, Layout, preset)
from motionvla_jax.sim import metaworld_env as mw
from motionvla_jax.sim.generate import DATASET, GenerateConfig, generate

# ---- training configs ------------------------------------------------------------------------------------------

def train_config(config: ExperimentConfig, *, stage: str, data_dir: Path, steps: int, name: str,
                 motion_method: str = "adaptive", init_from: Path | None = None):
    """A ``TrainConfig`` from the training room's tiny presets with this experiment's data, steps and init."""
    from motionvla_jax.train import presets
    from motionvla_jax.train.config import InitConfig

    base = presets.get({"pretrain": "tiny-pretrain-oxe7", "finetune": "tiny-finetune-libero_spatial",
                        "action_only": "tiny-action_only-libero_spatial"}[stage])
    data = dataclasses.replace(base.data, datasets=(DATASET,), data_dir=str(data_dir), motion_method=motion_method,
                               seed=config.seed)
    init = (InitConfig(kind="checkpoint", checkpoint=str(init_from), seed=config.seed) if init_from is not None
            else InitConfig(kind="random", seed=config.seed))
    size = config.model_image_size
    model = base.model.replace(dino=base.model.dino.replace(image_size=size),
                               siglip=base.model.siglip.replace(image_size=size),
                               state_dim=mw.STATE_DIM if config.state else 0)
    return base.replace(
        name=name, model=model, data=dataclasses.replace(data, image_size=size, state=config.state), steps=steps,
        batch_size=config.batch_size, init=init,
        optim=dataclasses.replace(base.optim, lr=config.lr),
        checkpoint=dataclasses.replace(base.checkpoint, every=steps, keep=1),
        log=dataclasses.replace(base.log, tensorboard=False),
    )


def _train(config, workdir: Path) -> Path:
    from motionvla_jax.train.checkpoint import checkpoint_dir
    from motionvla_jax.train.loop import train

    done = checkpoint_dir(workdir) / str(config.steps)
    saved = workdir / "config.json"
    if saved.is_file():  # a rerun reuses finished runs: only those of the same model (image size, state token, ...)
        if not _same_model(json.loads(saved.read_text()).get("model"), config.model):
            raise ExperimentError(f"{workdir} holds a run of another model (image size, state token or size "
                                  f"changed); use another --out")
    if done.is_dir():
        print(f"[train] {workdir.name}: reusing the finished run in {workdir} (step {config.steps})", file=sys.stderr)
    else:
        earlier = sorted(int(p.name) for p in checkpoint_dir(workdir).glob("[0-9]*") if p.name.isdigit())
        if earlier:
            print(f"[train] {workdir.name}: resuming from its checkpoint at step {earlier[-1]}", file=sys.stderr)
        result = train(config, str(workdir))
        if result.preempted:  # SIGTERM: the checkpoint is saved; the later arms must not start from a half run
            raise ExperimentError(f"{workdir.name}: stopped by SIGTERM at step {result.step} of {config.steps}, "
                                  f"checkpoint saved; rerun the same command to resume")
    return workdir


def _same_model(saved: object, model) -> bool:
    """Whether a run's recorded model config is ``model``. Read through the config type, so a run recorded before a
    field existed counts as that field's default (the model it trained is the same)."""
    from motionvla_jax.config_io import ConfigDecodeError, from_dict

    try:
        return from_dict(type(model), saved) == model
    except ConfigDecodeError:
        return False


def stage_plan(config: ExperimentConfig, layout: Layout) -> list[tuple[str, object, Path | None]]:
    """(run name, TrainConfig, the run it starts from) in the order they must run."""
    plan = []
    stage1 = {"motion_pretrain": ("stage1_adaptive", "adaptive"), "raw_motion": ("stage1_fixed", "fixed")}
    for arm in config.arms:
        if arm in stage1:
            name, method = stage1[arm]
            plan.append((name, train_config(config, stage="pretrain", data_dir=layout.source,
                                            steps=config.stage1_steps, name=f"mw-{name}", motion_method=method),
                         None))
    for arm in config.arms:
        start = layout.run(stage1[arm][0]) if arm in stage1 else None
        stage = "action_only" if arm == "action_only" else "finetune"
        plan.append((arm, train_config(config, stage=stage, data_dir=layout.target, steps=config.stage2_steps,
                                       name=f"mw-{arm}", init_from=start), start))
    return plan


# ---- motion references -----------------------------------------------------------------------------------------

def motion_reference(data_dir: Path):
    """The labeler's quantiles over the target data's motion signal (what stage 2's labels were made with)."""
    from motionvla_jax import motion
    from motionvla_jax.data.records import motion_signal
    from motionvla_jax.data.registry import get
    from motionvla_jax.data.sources import open_dataset
    from motionvla_jax.sim.evaluate import MotionReference

    source = open_dataset(DATASET, str(data_dir))
    signals = np.concatenate([motion_signal(source[i]) for i in range(len(source))])
    q01, q99 = motion.action_stats(signals)
    return MotionReference(fps=get(DATASET).fps, q01=np.asarray(q01), q99=np.asarray(q99))


def heldout_motion_accuracy(policy, data_dir: Path, reference) -> dict | None:
    """Generated motion vs the labels of held-out expert demonstrations (exact match and per axis)."""
    from motionvla_jax import motion
    from motionvla_jax.data.records import motion_signal
    from motionvla_jax.data.sources import open_dataset

    if not getattr(policy, "generates_motion", True):
        return None
    source = open_dataset(DATASET, str(data_dir))
    said, truth = [], []
    for i in range(len(source)):
        episode = source[i].decode_images()
        codes = motion.label(motion_signal(episode), reference.fps, reference.q01, reference.q99,
                             method=reference.method)
        for t in range(len(episode)):
            extra = {"state": episode.proprio[t]} if policy.state_dim else {}
            result = policy.infer(episode.images[t], episode.instruction, **extra)
            said.append(motion.text_to_code(result.motion))
            truth.append(codes[t])
    if not said:
        return None
    said_arr, truth_arr = np.stack(said), np.stack(truth)
    return {"exact": float((said_arr == truth_arr).all(1).mean()), "per_axis": float((said_arr == truth_arr).mean()),
            "steps": len(said)}


# ---- evaluation ------------------------------------------------------------------------------------------------

def _evaluate_arm(config: ExperimentConfig, layout: Layout, arm: str, reference, *, progress: bool) -> dict:
    from motionvla_jax.policy import Policy
    from motionvla_jax.sim import evaluate as ev

    path = layout.eval(arm)
    policy = Policy.from_checkpoint(str(layout.run(arm)))
    if path.is_file():
        cached = json.loads(path.read_text())
        if cached.get("step") == policy.step and cached.get("checkpoint") == policy.checkpoint:
            print(f"[eval] {arm}: reusing {path} (the same checkpoint)", file=sys.stderr)
            return cached
    eval_config = ev.EvalConfig(tasks=config.target_tasks, episodes=config.eval_episodes,
                                image_size=config.image_size, max_steps=config.eval_max_steps, keep_frames=1)
    evaluator = ev.MetaWorldEvaluator(eval_config, motion_reference=reference if policy.generates_motion else None,
                                      progress=progress, desc=f"closed loop {arm}")
    start = time.perf_counter()
    if arm == config.server_arm:
        from motionvla_client.adapter import ServerPolicy

        from motionvla_jax.policy.server import PolicyServer, ServerConfig

        with PolicyServer(policy, ServerConfig(port=0)) as server:
            client = ServerPolicy("127.0.0.1", server.port)
            try:
                values = dict(evaluator.run(client))
            finally:
                client.close()
        via = "server"
    else:
        values = dict(evaluator.run(policy))
        via = "in-process"
    result = evaluator.last
    seconds = time.perf_counter() - start
    heldout = heldout_motion_accuracy(policy, layout.heldout, reference) if config.heldout_episodes else None
    agreement = None
    if policy.generates_motion:
        agreement = ev.motion_agreement([e for t in result.tasks.values() for e in t.episodes], reference)
    table = result.table()
    out = {"arm": arm, "checkpoint": policy.checkpoint, "step": policy.step, "via": via,
           "tasks": table["tasks"], "average": table["average"],
           "motion": {"heldout": heldout, "closed_loop_agreement": agreement},
           "infer_ms_per_step": values["infer_ms_per_step"], "eval_seconds": seconds,
           "episodes": [{"task": e.task, "init": e.label, "success": e.success, "steps": e.steps,
                         "motions": e.motions} for t in result.tasks.values() for e in t.episodes]}
    frames = {}
    for task, t in result.tasks.items():
        kept = next((e for e in t.episodes if e.frames), None)
        if kept is not None:
            frames[task] = np.stack(kept.frames)
            frames[task + "::motions"] = np.asarray(kept.motions)
            frames[task + "::success"] = np.asarray(kept.success)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(layout.frames(arm), **frames)
    path.write_text(json.dumps(out, indent=2))
    return out


# ---- the whole run ---------------------------------------------------------------------------------------------

def _datasets(config: ExperimentConfig, layout: Layout, progress: bool) -> dict:
    specs = [("source", layout.source, config.source_tasks, config.source_episodes, config.seed),
             ("target", layout.target, config.target_tasks, config.target_episodes, config.seed)]
    if config.heldout_episodes:
        specs.append(("heldout", layout.heldout, config.target_tasks, config.heldout_episodes, HELDOUT_SEED))
    out = {}
    for name, path, tasks, episodes, seed in specs:
        if progress:
            print(f"[data] {name}: {', '.join(tasks)} x {episodes} demonstrations", file=sys.stderr)
        result = generate(GenerateConfig(tasks=tasks, episodes=episodes, out=str(path), image_size=config.image_size,
                                         seed=seed), progress=progress)
        out[name] = {"path": str(result.path), "episodes": result.episodes, "steps": result.steps,
                     "expert_failures": result.failures}
    return out


def run(config: ExperimentConfig, out: str | os.PathLike, *, progress: bool = True,
        compile_cache: str | None = None, log: Callable[[str], None] | None = None) -> dict:
    """Everything: data, training of every arm, closed-loop evaluation, the report. Returns ``results.json``."""
    from motionvla_jax.experiment import report

    log = log or (lambda text: print(text, file=sys.stderr))
    layout = Layout(Path(out).absolute())
    layout.out.mkdir(parents=True, exist_ok=True)
    timing: dict[str, float] = {}
    restore = _compile_cache(compile_cache)
    try:
        t0 = time.perf_counter()
        data = _datasets(config, layout, progress)
        timing["data_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        for name, train_cfg, start in stage_plan(config, layout):
            log(f"[train] {name}: {train_cfg.name}, {train_cfg.steps} steps"
                + (f", from {start.name}" if start is not None else ", from random init"))
            _train(train_cfg, layout.run(name))
        timing["train_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        reference = motion_reference(layout.target)
        evals = {}
        for arm in config.arms:
            log(f"[eval] {arm}: {config.eval_episodes} initial states x {len(config.target_tasks)} tasks"
                + (" (through motionvla serve + openpi client)" if arm == config.server_arm else ""))
            evals[arm] = _evaluate_arm(config, layout, arm, reference, progress=progress)
        timing["eval_s"] = time.perf_counter() - t0
    finally:
        restore()
    results = report.write_report(config, layout, data, evals, timing)
    log(report.summary_text(results, layout.out))
    return results


def _compile_cache(path: str | None) -> Callable[[], None]:
    """Share compiled programs between the arms' runs (same shapes, same programs) through jax's disk cache."""
    if not path:
        return lambda: None
    import jax

    keys = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs")
    old = {k: getattr(jax.config, k) for k in keys}
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)

    def restore():
        for k, v in old.items():
            jax.config.update(k, v)

    return restore
