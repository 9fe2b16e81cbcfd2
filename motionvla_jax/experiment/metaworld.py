"""The paper's experiment on one CPU: Meta-World demonstrations, two-stage training, closed-loop success per arm.

Arms (same model, data, stage-2 step budget; seed ``s`` means the same random init and data order for every arm):

* ``motion_pretrain``: stage 1 motion only (``pretrain``) on the *source* tasks, then stage 2 motion + action
  (``finetune``) on the *target* tasks, initialized from stage 1;
* ``action_pretrain``: the paper's rival: stage 1 actions only (``action_only``) on the same sources, then stage 2
  actions only ("after pretrain, w/o motion");
* ``from_scratch``: stage 2 motion + action on the target tasks only;
* ``action_only``: the paper's "w/o motion": stage 2 actions only;
* ``raw_motion``: stage 1 on the fixed-threshold labels ("raw motion" row of the ablation), then ``finetune``;
* ``motion_drop``: ``motion_pretrain``'s stage 1, then stage 2 with the motion turn dropped from a share of the
  samples (``motion_drop_rate``), evaluated speaking motion and without it (``Policy(skip_motion=True)``).

Stage-1 sources are one robot convention (``uniform``: the registered ``metaworld_v3``) or three simulated robots
that disagree in rate, units, axes and gripper (``discrepant``, ``sim.robots``), each a declared RLDS dataset.
Seeded arms are trained with ``seeds`` seeds; every arm x seed is evaluated in closed loop on the same fixed
initial states per target task (``sim.evaluate``); one arm can go through ``motionvla serve``'s websocket protocol
and the published openpi client. Training goes through the training room's ``train(config, workdir)`` with configs
derived from its tiny presets. Every run and evaluation resumes: a rerun of the same command (or a longer one)
reuses the data and every finished seed, and continues a half-trained one from its checkpoint.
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
    ARM_LABELS, ARMS, BASELINE, HELDOUT_SEED, PRESETS, RIVAL, STAGE1, STAGE2, ExperimentConfig, ExperimentError,
    Layout, preset)
from motionvla_jax.sim import metaworld_env as mw
from motionvla_jax.sim import robots
from motionvla_jax.sim.generate import DATASET, GenerateConfig, generate

# ---- training configs ------------------------------------------------------------------------------------------

def source_datasets(config: ExperimentConfig) -> tuple[str, ...]:
    """The stage-1 dataset names: ``metaworld_v3`` (uniform) or the robots that record a source task."""
    if config.sources == "uniform":
        return (DATASET,)
    return tuple(robots.assign(config.source_tasks))


def train_config(config: ExperimentConfig, *, stage: str, data_dir: Path, steps: int, name: str,
                 motion_method: str = "adaptive", init_from: Path | None = None, seed: int | None = None,
                 datasets: tuple[str, ...] = (DATASET,), motion_drop_rate: float = 0.0):
    """A ``TrainConfig`` from the training room's tiny presets with this experiment's data, steps and init."""
    from motionvla_jax.train import presets
    from motionvla_jax.train.config import InitConfig

    base = presets.get({"pretrain": "tiny-pretrain-oxe7", "finetune": "tiny-finetune-libero_spatial",
                        "action_only": "tiny-action_only-libero_spatial"}[stage])
    seed = config.seed if seed is None else seed
    data = dataclasses.replace(base.data, datasets=datasets, data_dir=str(data_dir), motion_method=motion_method,
                               seed=seed, motion_drop_rate=motion_drop_rate)
    init = (InitConfig(kind="checkpoint", checkpoint=str(init_from), seed=seed) if init_from is not None
            else InitConfig(kind="random", seed=seed))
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
        recorded = json.loads(saved.read_text())
        if not _same_model(recorded.get("model"), config.model):
            raise ExperimentError(f"{workdir} holds a run of another model (image size, state token or size "
                                  f"changed); use another --out")
        data = recorded.get("data") or {}
        if (tuple(data.get("datasets") or ()), data.get("stage")) != (config.data.datasets, config.data.stage):
            raise ExperimentError(f"{workdir} holds a run on other data ({data.get('datasets')}, stage "
                                  f"{data.get('stage')}); use another --out")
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


def stage_plan(config: ExperimentConfig, layout: Layout) -> list[tuple[str, int, object, Path | None]]:
    """(run name, seed, TrainConfig, the run it starts from) in the order they must run: seed by seed (all arms of
    seed s before seed s + 1, so a stopped full run has whole seeds to report), stage 1 before the stage 2 that
    starts from it. A stage-1 run shared by two arms (motion_pretrain, motion_drop) is planned once."""
    plan, planned = [], set()
    seeds = sorted({s for arm in config.arms for s in config.seeds_of(arm)})
    for seed in seeds:
        arms = [a for a in config.arms if seed in config.seeds_of(a)]
        for arm in arms:
            if arm in STAGE1 and (STAGE1[arm][0], seed) not in planned:
                name, stage, method = STAGE1[arm]
                planned.add((name, seed))
                plan.append((name, seed, train_config(config, stage=stage, data_dir=layout.source,
                                                      steps=config.stage1_steps, name=f"mw-{name}-s{seed}",
                                                      motion_method=method, seed=seed,
                                                      datasets=source_datasets(config)), None))
        for arm in arms:
            start = layout.run(STAGE1[arm][0], seed) if arm in STAGE1 else None
            drop = config.motion_drop_rate if arm == "motion_drop" else 0.0
            plan.append((arm, seed, train_config(config, stage=STAGE2[arm], data_dir=layout.target,
                                                 steps=config.stage2_steps, name=f"mw-{arm}-s{seed}",
                                                 init_from=start, seed=seed, motion_drop_rate=drop), start))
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

def _eval_settings(config: ExperimentConfig) -> dict:
    return {"tasks": list(config.target_tasks), "episodes": config.eval_episodes, "max_steps": config.eval_max_steps,
            "image_size": config.image_size}


def evaluate_arm(config: ExperimentConfig, layout: Layout, arm: str, seed: int, reference, *, variant: str = "",
                 progress: bool = True) -> dict:
    """One arm and seed in closed loop (cached in ``layout.eval``: reused while checkpoint, step and settings
    match). ``variant="skip_motion"``: the same checkpoint decoding its actions without the motion text."""
    from motionvla_jax.policy import Policy
    from motionvla_jax.sim import evaluate as ev

    path = layout.eval(arm, seed, variant)
    policy = Policy.from_checkpoint(str(layout.run(arm, seed)), skip_motion=variant == "skip_motion")
    settings = _eval_settings(config)
    if path.is_file():
        cached = json.loads(path.read_text())
        if (cached.get("step"), cached.get("checkpoint"), cached.get("settings")) == (policy.step, policy.checkpoint,
                                                                                       settings):
            print(f"[eval] {arm}: reusing {path} (the same checkpoint and settings)", file=sys.stderr)
            return cached
    speaks = policy.generates_motion and not policy.skip_motion
    eval_config = ev.EvalConfig(tasks=config.target_tasks, episodes=config.eval_episodes,
                                image_size=config.image_size, max_steps=config.eval_max_steps,
                                keep_frames=0 if variant else 1)
    desc = f"closed loop {arm} s{seed}" + (f" {variant}" if variant else "")
    evaluator = ev.MetaWorldEvaluator(eval_config, motion_reference=reference if speaks else None,
                                      progress=progress, desc=desc)
    start = time.perf_counter()
    if arm == config.server_arm and not variant and seed == config.seed:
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
    heldout = heldout_motion_accuracy(policy, layout.heldout, reference) if config.heldout_episodes and speaks \
        else None
    agreement = None
    if speaks:
        agreement = ev.motion_agreement([e for t in result.tasks.values() for e in t.episodes], reference)
    table = result.table()
    steps_taken = sum(e.steps for t in result.tasks.values() for e in t.episodes)
    infer_ms = values["infer_ms_per_step"]
    out = {"arm": arm, "seed": seed, "variant": variant or "speak_motion", "checkpoint": policy.checkpoint,
           "step": policy.step, "via": via, "settings": settings,
           "tasks": table["tasks"], "average": table["average"],
           "motion": {"heldout": heldout, "closed_loop_agreement": agreement},
           "infer_ms_per_step": infer_ms, "control_hz": 1000.0 / infer_ms if infer_ms else None,
           "policy_steps": steps_taken, "eval_seconds": seconds,
           "episodes": [{"task": e.task, "init": e.label, "success": e.success, "steps": e.steps,
                         "motions": e.motions} for t in result.tasks.values() for e in t.episodes]}
    path.parent.mkdir(parents=True, exist_ok=True)
    if not variant:
        frames = {}
        for task, t in result.tasks.items():
            kept = next((e for e in t.episodes if e.frames), None)
            if kept is not None:
                frames[task] = np.stack(kept.frames)
                frames[task + "::motions"] = np.asarray(kept.motions)
                frames[task + "::success"] = np.asarray(kept.success)
        np.savez_compressed(layout.frames(arm, seed), **frames)
    from motionvla_jax.atomic import write_text

    write_text(path, json.dumps(out, indent=2))
    return out


def steer_arm(config: ExperimentConfig, layout: Layout, arm: str, seed: int, *, progress: bool = True) -> dict:
    """The motion-steering check (``sim.steer``) of one motion arm, cached beside its evaluation."""
    from motionvla_jax.policy import Policy
    from motionvla_jax.sim import steer

    path = layout.steer(arm, seed)
    policy = Policy.from_checkpoint(str(layout.run(arm, seed)))
    steer_config = steer.SteerConfig(tasks=config.target_tasks, episodes=config.steer_episodes,
                                     image_size=config.image_size)
    if path.is_file():
        cached = json.loads(path.read_text())
        if cached.get("step") == policy.step and cached.get("config") == json.loads(json.dumps(
                dataclasses.asdict(steer_config))):
            print(f"[steer] {arm}: reusing {path} (the same checkpoint and settings)", file=sys.stderr)
            return cached
    out = {"arm": arm, "seed": seed, "step": policy.step, **steer.steer(policy, steer_config, progress=progress)}
    from motionvla_jax.atomic import write_text

    write_text(path, json.dumps(out, indent=2))
    return out


# ---- the whole run ---------------------------------------------------------------------------------------------

def _datasets(config: ExperimentConfig, layout: Layout, progress: bool) -> dict:
    specs = [("target", layout.target, config.target_tasks, config.target_episodes, config.seed, robots.STANDARD)]
    if config.sources == "uniform":
        specs.insert(0, ("source", layout.source, config.source_tasks, config.source_episodes, config.seed,
                         robots.STANDARD))
    else:
        for name, tasks in robots.assign(config.source_tasks).items():
            specs.insert(len(specs) - 1, (f"source {name}", layout.source, tasks, config.source_episodes,
                                          config.seed, robots.by_name(name)))
    if config.heldout_episodes:
        specs.append(("heldout", layout.heldout, config.target_tasks, config.heldout_episodes, HELDOUT_SEED,
                      robots.STANDARD))
    out = {}
    for name, path, tasks, episodes, seed, robot in specs:
        if progress:
            print(f"[data] {name}: {', '.join(tasks)} x {episodes} demonstrations", file=sys.stderr)
        result = generate(GenerateConfig(tasks=tasks, episodes=episodes, out=str(path), image_size=config.image_size,
                                         seed=seed, robot=robot), progress=progress)
        out[name] = {"path": str(result.path), "episodes": result.episodes, "steps": result.steps,
                     "expert_failures": result.failures, "control_hz": robot.control_hz, "unit": robot.unit,
                     "axes": list(robot.axes), "gripper": robot.gripper}
    return out


def run(config: ExperimentConfig, out: str | os.PathLike, *, progress: bool = True,
        compile_cache: str | None = None, log: Callable[[str], None] | None = None) -> dict:
    """Everything: data, training of every arm and seed, closed-loop evaluation, the report. Returns
    ``results.json``'s content. Seed by seed: every arm of a seed is trained and evaluated before the next seed."""
    from motionvla_jax.experiment import report

    log = log or (lambda text: print(text, file=sys.stderr))
    layout = Layout(Path(out).absolute(), config.sources)
    layout.out.mkdir(parents=True, exist_ok=True)
    timing: dict[str, float] = {"data_s": 0.0, "train_s": 0.0, "eval_s": 0.0}
    restore = _compile_cache(compile_cache)
    evals: dict[str, dict[int, dict]] = {arm: {} for arm in config.arms}
    skips: dict[str, dict[int, dict]] = {arm: {} for arm in config.skip_motion_eval if arm in config.arms}
    steering: dict[str, dict] = {}
    try:
        t0 = time.perf_counter()
        data = _datasets(config, layout, progress)
        timing["data_s"] = time.perf_counter() - t0
        reference = motion_reference(layout.target)
        plan = stage_plan(config, layout)
        for seed in sorted({seed for _, seed, _, _ in plan}):
            t0 = time.perf_counter()
            for name, s, train_cfg, start in plan:
                if s != seed:
                    continue
                log(f"[train] {name} seed {seed}: {train_cfg.name}, {train_cfg.steps} steps"
                    + (f", from {start.name}" if start is not None else ", from random init"))
                _train(train_cfg, layout.run(name, seed))
            timing["train_s"] += time.perf_counter() - t0
            t0 = time.perf_counter()
            for arm in config.arms:
                if seed not in config.seeds_of(arm):
                    continue
                log(f"[eval] {arm} seed {seed}: {config.eval_episodes} initial states x {len(config.target_tasks)} "
                    f"tasks" + (" (through motionvla serve + openpi client)"
                                if arm == config.server_arm and seed == config.seed else ""))
                evals[arm][seed] = evaluate_arm(config, layout, arm, seed, reference, progress=progress)
                if arm in skips:
                    log(f"[eval] {arm} seed {seed}: actions without the motion text")
                    skips[arm][seed] = evaluate_arm(config, layout, arm, seed, reference, variant="skip_motion",
                                                    progress=progress)
                if config.steer_episodes and seed == config.seed and STAGE2[arm] == "finetune" and not steering:
                    log(f"[steer] {arm} seed {seed}: forced direction words, {config.steer_episodes} initial states "
                        f"x {len(config.target_tasks)} tasks")
                    steering[arm] = steer_arm(config, layout, arm, seed, progress=progress)
            timing["eval_s"] += time.perf_counter() - t0
    finally:
        restore()
    results = report.write_report(config, layout, data, evals, timing, skips=skips, steering=steering)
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
