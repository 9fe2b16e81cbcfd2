"""Meta-World scripted-expert demonstrations -> a real RLDS dataset (tfds, array_record), resumable.

Per task, the expert runs from initial states ``initial_states(task, seed, ...)`` until ``episodes`` of them
succeed (failures are skipped and counted). The 80 Hz physics is recorded at 10 Hz: every dataset step holds the
frame and hand state at the start of its 8-step window and the 7-D action that sums the window's clipped commands
(``metaworld_env.standard_action``); the episode stops with the window in which the task first succeeds.

``GenerateConfig.robot`` records the same experts as another simulated robot (``sim.robots``: its rate, units,
axes and gripper sign), under the robot's dataset name with its ``motionvla_dataset.json`` declaration beside it.

Resumable: each finished episode is kept as an ``.npz`` under ``OUT/.metaworld_episodes/`` (keyed by task, seed,
index, image size and camera), so an interrupted run redoes only what is missing; the RLDS dataset itself is written
once at the end through the project's tfds writer (``data.fixtures.write_episodes``). Deterministic per seed.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np

from motionvla_client.results import package_versions
from motionvla_jax.sim import metaworld_env as mw
from motionvla_jax.sim import robots as rb

DATASET = "metaworld_v3"  # registry name; DIR/metaworld_v3/1.0.0
VERSION = "1.0.0"
MAX_TRIES_FACTOR = 3  # give up on a task after this many times ``episodes`` initial states


@dataclasses.dataclass(frozen=True)
class GenerateConfig:
    tasks: tuple[str, ...]
    episodes: int  # successful episodes per task
    out: str  # data dir: the dataset lands at OUT/metaworld_v3/1.0.0
    image_size: int = 128
    seed: int = 0  # first MT1 seed of the initial states
    camera: mw.CameraConfig = mw.CameraConfig()
    overwrite: bool = False
    robot: rb.RobotConvention = rb.STANDARD  # the recording convention; STANDARD = the registered metaworld_v3

    def __post_init__(self):
        object.__setattr__(self, "tasks", mw.check_tasks(self.tasks))
        if self.episodes < 1:
            raise mw.SimError(f"--episodes must be >= 1, got {self.episodes}")
        if not 16 <= self.image_size <= 512:
            raise mw.SimError(f"--image-size must be in [16, 512], got {self.image_size}")
        if not 0 <= self.seed < mw.EVAL_SEED:
            raise mw.SimError(f"--seed must be in [0, {mw.EVAL_SEED}) (evaluation uses the seeds from there)")


@dataclasses.dataclass(frozen=True)
class ExpertEpisode:
    task: str
    seed: int
    index: int
    images: np.ndarray  # uint8 [T, S, S, 3]
    actions: np.ndarray  # float32 [T, 7]
    states: np.ndarray  # float32 [T, 8]
    full_states: np.ndarray  # float32 [T, 39] Meta-World observation at each step
    success_substep: int  # physics step (1-based) at which the task first succeeded; -1 = never

    @property
    def success(self) -> bool:
        return self.success_substep > 0

    def __len__(self) -> int:
        return len(self.actions)


def expert_episode(env: mw.MetaWorldEnv, init: mw.InitialState, policy, substeps: int = mw.SUBSTEPS
                   ) -> ExpertEpisode:
    """Run the scripted expert from ``init``, one dataset step per ``substeps`` physics steps (see the module
    docstring); actions in the project's standard convention."""
    obs = env.reset(init)
    images, actions, states, full, window = [], [], [], [], []
    success_at = -1
    while not env.done:
        if not window:  # start of a dataset step: its observation
            images.append(env.render())
            states.append(env.hand_state())
            full.append(np.asarray(obs, np.float32))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "Constant(s) may be too high": the commands are clipped below
            command = mw.clip_command(policy.get_action(obs))
        window.append(command)
        obs, _, ok = env.step(command)
        if ok and success_at < 0:
            success_at = env.sim_steps
        if len(window) == substeps or success_at > 0 or env.done:
            actions.append(mw.standard_action(np.stack(window)))
            window = []
            if success_at > 0:
                break
    return ExpertEpisode(init.task, init.seed, init.index, np.stack(images), np.stack(actions), np.stack(states),
                         np.stack(full), success_at)


def rlds_episode(episode: ExpertEpisode, image_encoder, robot: rb.RobotConvention = rb.STANDARD) -> dict:
    """One episode as a nested dict in the raw schema of ``data.schemas.metaworld_schema``, as ``robot`` records
    it (its action units, axes and gripper; its hand-state axes)."""
    instruction = mw.TASKS[episode.task]
    n = len(episode)
    actions, states = episode.actions, episode.states
    if robot != rb.STANDARD:
        actions, states = robot.encode_actions(actions), robot.encode_states(states)
    steps = []
    for t in range(n):
        last = t == n - 1
        steps.append({
            "is_first": t == 0, "is_last": last, "is_terminal": last and episode.success,
            "reward": np.float32(last and episode.success), "discount": np.float32(1.0),
            "action": actions[t], "language_instruction": instruction,
            "observation": {"image": image_encoder(episode.images[t]), "state": states[t],
                            "full_state": episode.full_states[t]},
        })
    meta = {"file_path": f"metaworld/{episode.task}/seed{episode.seed}/{episode.index}", "task": episode.task,
            "init_seed": np.int32(episode.seed), "init_index": np.int32(episode.index),
            "success_substep": np.int32(episode.success_substep), "control_hz": np.float32(robot.control_hz),
            "sim_hz": np.float32(mw.SIM_HZ)}
    return {"steps": steps, "episode_metadata": meta}


def _cache_key(config: GenerateConfig, init: mw.InitialState) -> str:
    camera = json.dumps(dataclasses.asdict(config.camera), sort_keys=True)
    digest = hashlib.sha256(f"{config.image_size}|{camera}|{config.robot.substeps}".encode()).hexdigest()[:10]
    return f"{init.task}_s{init.seed}_{init.index}_{digest}.npz"


def _save(path: Path, episode: ExpertEpisode) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    os.close(fd)
    with open(tmp, "wb") as f:
        np.savez_compressed(f, images=episode.images, actions=episode.actions, states=episode.states,
                            full_states=episode.full_states, success_substep=episode.success_substep)
    os.replace(tmp, path)


def _load(path: Path, init: mw.InitialState) -> ExpertEpisode:
    with np.load(path) as z:
        return ExpertEpisode(init.task, init.seed, init.index, z["images"], z["actions"], z["states"],
                             z["full_states"], int(z["success_substep"]))


@dataclasses.dataclass(frozen=True)
class GenerateResult:
    path: Path  # OUT/NAME/1.0.0 (NAME: metaworld_v3 or the robot's)
    episodes: dict[str, int]  # successful episodes per task
    failures: dict[str, int]  # expert failures skipped per task
    steps: int


def generate(config: GenerateConfig, *, progress: bool = True) -> GenerateResult:
    """Generate (or finish generating) the dataset of ``config``; see the module docstring."""
    from tqdm import tqdm

    from motionvla_jax.data import fixtures
    from motionvla_jax.data.schemas import metaworld_schema

    name, robot = config.robot.name, config.robot
    final = Path(config.out) / name / VERSION
    fields = {"tasks": list(config.tasks), "episodes": config.episodes, "image_size": config.image_size,
              "seed": config.seed, "camera": dataclasses.asdict(config.camera)}
    if robot != rb.STANDARD:
        fields["robot"] = dataclasses.asdict(robot)
    request = json.loads(json.dumps(fields))
    marker = final / "generation.json"
    if final.exists():
        if marker.is_file() and json.loads(marker.read_text())["request"] == request and not config.overwrite:
            info = json.loads(marker.read_text())
            print(f"reusing {final}: generated earlier by the same request ({sum(info['episodes'].values())} "
                  f"episodes; --overwrite makes it anew)", file=sys.stderr)
            return GenerateResult(final, info["episodes"], info["failures"], info["steps"])
        if not config.overwrite:
            raise mw.SimError(f"{final} already exists (from another request); pass --overwrite to replace it")
    cache = Path(config.out) / ".metaworld_episodes"
    cache.mkdir(parents=True, exist_ok=True)
    kept: list[ExpertEpisode] = []
    reused = 0  # episodes an earlier (interrupted) run recorded
    counts = {task: 0 for task in config.tasks}
    failures = {task: 0 for task in config.tasks}
    bar = tqdm(total=config.episodes * len(config.tasks), desc="metaworld experts", unit="ep", disable=not progress,
               file=sys.stderr, dynamic_ncols=True)
    for task in config.tasks:
        env = None
        policy = mw.expert_policy(task)
        try:
            for init in mw.initial_states(task, config.seed, config.episodes * MAX_TRIES_FACTOR):
                path = cache / _cache_key(config, init)
                if path.is_file():
                    episode = _load(path, init)
                    reused += 1
                else:
                    env = env or mw.MetaWorldEnv(task, image_size=config.image_size, camera=config.camera)
                    episode = expert_episode(env, init, policy, robot.substeps)
                    _save(path, episode)
                if not episode.success:
                    failures[task] += 1
                    continue
                kept.append(episode)
                counts[task] += 1
                bar.update(1)
                bar.set_postfix_str(f"{task} {len(episode)} steps")
                if counts[task] == config.episodes:
                    break
        finally:
            if env is not None:
                env.close()
        if counts[task] < config.episodes:
            raise mw.SimError(f"{task}: the scripted expert succeeded in only {counts[task]} of "
                              f"{config.episodes * MAX_TRIES_FACTOR} initial states (needed {config.episodes})")
    bar.close()
    if reused:
        print(f"reused {reused} expert episodes recorded earlier in {cache}", file=sys.stderr)
    schema = metaworld_schema(config.image_size)
    episodes = [rlds_episode(e, fixtures.encode_jpeg, robot) for e in kept]
    steps = sum(len(e) for e in kept)
    # Written beside the final place and renamed into it with its marker: DIR/NAME/VERSION is complete or absent.
    with tempfile.TemporaryDirectory(prefix=".metaworld_write_", dir=config.out) as scratch:
        written = fixtures.write_episodes(name, VERSION, {"train": episodes}, scratch, schema=schema,
                                          description=_description(config))
        (written / marker.name).write_text(json.dumps(
            {"request": request, "episodes": counts, "failures": failures, "steps": steps,
             "control_hz": robot.control_hz, "sim_hz": mw.SIM_HZ,
             "versions": package_versions(("metaworld", "mujoco", "gymnasium", "tensorflow-datasets"))}, indent=2))
        if final.exists():
            shutil.rmtree(final)
        final.parent.mkdir(parents=True, exist_ok=True)
        if robot != rb.STANDARD:  # declared like a user's own dataset, beside its versions (before them)
            from motionvla_jax.atomic import write_text
            from motionvla_jax.data.declared import DECLARATION_FILE

            write_text(final.parent / DECLARATION_FILE, json.dumps(robot.declaration(), indent=2) + "\n")
        os.replace(written, final)
    return GenerateResult(final, counts, failures, steps)


def _description(config: GenerateConfig) -> str:
    if config.robot != rb.STANDARD:
        return (f"Meta-World v3 scripted-expert demonstrations ({', '.join(config.tasks)}) recorded as the simulated "
                f"robot {config.robot.name}: {config.robot.declaration()['notes']}. Images {config.image_size}px. "
                f"Declared in ../motionvla_dataset.json.")
    return (f"Meta-World v3 scripted-expert demonstrations ({', '.join(config.tasks)}), recorded at "
            f"{mw.CONTROL_HZ:g} Hz from {mw.SIM_HZ:g} Hz physics ({mw.SUBSTEPS} physics steps per step; action = "
            f"sum of the clipped xyz commands x {mw.ACTION_SCALE_M} m in the standard frame +x forward/+y left/+z up, "
            f"zero rotation, gripper 1 = open). Images {config.image_size}x{config.image_size}, upright. "
            f"Generated by motionvla sim generate metaworld --seed {config.seed}.")
