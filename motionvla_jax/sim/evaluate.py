"""Closed-loop evaluation of a policy in Meta-World: success rate per task over a fixed set of initial states.

A policy is anything with ``infer(image, instruction) -> result`` where ``result.action`` is the 7-D action in the
project's convention and ``result.motion`` the motion text ("" if it generates none): ``motionvla_jax.policy.Policy``
in process, or ``motionvla_client.adapter.ServerPolicy`` for a ``motionvla serve`` server through the published
openpi client. Each action is applied over the ``SUBSTEPS`` = 8 physics steps it stands for (the data were recorded
at 10 Hz, ``sim.generate``). Initial states come from Meta-World's own sampler at seeds from ``EVAL_SEED`` on, a
block disjoint from the training data, identical for every policy evaluated.

Success is Meta-World's ``info["success"]`` at any physics step within the 500-step limit (as for the experts).
``motion_agreement`` compares the motion the policy *said* at each step with the motion label of what the hand then
*did* (the project's labeler on the realized hand path, with the training data's quantiles): the closed-loop
counterpart of motion accuracy.

``MetaWorldEvaluator.run(policy)`` yields ``(name, value)`` pairs in big_vision's evaluator style.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Iterator, Sequence

import numpy as np

from motionvla_jax.sim import metaworld_env as mw

DEFAULT_MAX_STEPS = mw.MAX_POLICY_STEPS


@dataclasses.dataclass(frozen=True)
class MotionReference:
    """What the realized hand path is labelled with: the training data's rate and labeler quantiles."""

    fps: float
    q01: np.ndarray
    q99: np.ndarray
    method: str = "adaptive"


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    tasks: tuple[str, ...]
    episodes: int = 10  # initial states per task
    image_size: int = 128  # rendered size; the policy resizes to what it was trained on
    seed: int = mw.EVAL_SEED
    max_steps: int = DEFAULT_MAX_STEPS
    camera: mw.CameraConfig = mw.CameraConfig()
    keep_frames: int = 1  # episodes per task whose frames are kept (for strips and gifs)

    def __post_init__(self):
        object.__setattr__(self, "tasks", mw.check_tasks(self.tasks))
        if self.episodes < 1:
            raise mw.SimError(f"evaluation episodes per task must be >= 1, got {self.episodes}")
        if not 1 <= self.max_steps <= DEFAULT_MAX_STEPS:
            raise mw.SimError(f"max_steps must be in [1, {DEFAULT_MAX_STEPS}], got {self.max_steps}")
        if self.keep_frames < 0:
            raise mw.SimError(f"keep_frames must be >= 0, got {self.keep_frames}")


@dataclasses.dataclass
class Episode:
    task: str
    label: str  # initial state, task/seedS/K
    success: bool
    steps: int  # policy steps taken
    motions: list[str]
    actions: np.ndarray  # float32 [steps, 7]
    states: np.ndarray  # float32 [steps + 1, 8] hand states before each step and after the last
    frames: list[np.ndarray] | None  # uint8 frames the policy saw (kept episodes only)
    seconds: float
    infer_ms: list[float]  # per policy call


@dataclasses.dataclass
class TaskResult:
    task: str
    episodes: list[Episode]

    @property
    def successes(self) -> int:
        return sum(e.success for e in self.episodes)

    @property
    def success_rate(self) -> float:
        return self.successes / len(self.episodes)

    @property
    def ci95(self) -> tuple[float, float]:
        from motionvla_client.stats import wilson_interval

        return wilson_interval(self.successes, len(self.episodes))


@dataclasses.dataclass
class EvalResult:
    tasks: dict[str, TaskResult]

    @property
    def average(self) -> float:
        """Mean of the per-task rates (the paper's Average column)."""
        return float(np.mean([t.success_rate for t in self.tasks.values()]))

    def table(self) -> dict:
        """``{"tasks": {TASK: {"success", "ci95", "episodes", "successes"}}, "average"}`` (Wilson 95% CIs)."""
        from motionvla_client.results import rate_entry

        return {"tasks": {name: rate_entry(t.successes, len(t.episodes)) for name, t in self.tasks.items()},
                "average": self.average}


def run_episode(env: mw.MetaWorldEnv, init: mw.InitialState, policy, *, max_steps: int,
                keep_frames: bool, jpeg: bool = True) -> Episode:
    """One closed-loop episode from ``init``: render, infer, apply the action over 8 physics steps, until success.

    A policy whose metadata lists a proprio state (``motionvla_client.adapter.state_dim``) gets the hand state
    before each step, as the dataset recorded it (``sim.generate``)."""
    from motionvla_client.adapter import state_dim
    from motionvla_client.images import jpeg_roundtrip

    proprio = state_dim(getattr(policy, "metadata", None) or {}) > 0

    start = time.perf_counter()
    env.reset(init)
    instruction = mw.TASKS[env.task]
    motions, actions, states, frames = [], [], [env.hand_state()], []
    infer_ms, success = [], False
    for _ in range(max_steps):
        image = env.render()
        if jpeg:  # the training images went through the dataset's JPEG encoding
            image = jpeg_roundtrip(image, quality=90)
        if keep_frames:
            frames.append(image)
        t0 = time.perf_counter()
        result = policy.infer(image, instruction, state=states[-1]) if proprio else policy.infer(image, instruction)
        infer_ms.append(1000 * (time.perf_counter() - t0))
        action = np.asarray(result.action, np.float32).reshape(-1)
        motions.append(str(getattr(result, "motion", "") or ""))
        actions.append(action)
        success = env.act(action)
        states.append(env.hand_state())
        if success or env.done:
            break
    return Episode(env.task, init.label, success, len(actions), motions, np.stack(actions), np.stack(states),
                   frames if keep_frames else None, time.perf_counter() - start, infer_ms)


def evaluate(policy, config: EvalConfig, *, progress: bool = True, desc: str = "closed loop") -> EvalResult:
    """Every task of ``config`` over its ``episodes`` fixed initial states; a tqdm bar per episode."""
    from tqdm import tqdm

    results: dict[str, TaskResult] = {}
    bar = tqdm(total=config.episodes * len(config.tasks), desc=desc, unit="ep", disable=not progress,
               file=sys.stderr, dynamic_ncols=True)
    for task in config.tasks:
        episodes = []
        with mw.MetaWorldEnv(task, image_size=config.image_size, camera=config.camera) as env:
            for k, init in enumerate(mw.initial_states(task, config.seed, config.episodes)):
                episode = run_episode(env, init, policy, max_steps=config.max_steps,
                                      keep_frames=k < config.keep_frames)
                episodes.append(episode)
                bar.update(1)
                bar.set_postfix_str(f"{task} {sum(e.success for e in episodes)}/{len(episodes)}")
        results[task] = TaskResult(task, episodes)
    bar.close()
    return EvalResult(results)


def motion_agreement(episodes: Sequence[Episode], reference: MotionReference) -> dict[str, float] | None:
    """How often the motion the policy said matches the label of the motion the hand then made.

    Both sides go through ``motion.text_to_code``; the realized side is ``motion.label`` on the differenced hand
    path (orientation zeroed, as the dataset standardizes it) with the training data's quantiles. Returns exact
    (all six axes) and per-axis agreement over all steps, or None when the policy generates no motion text.
    """
    from motionvla_jax import motion

    said, done = [], []
    for e in episodes:
        if not e.motions or not all(e.motions):
            return None
        states = np.zeros((len(e.states), 7), np.float32)
        states[:, :3] = e.states[:, :3]
        states[:-1, 6] = e.actions[:, 6] >= 0.5  # the gripper command in force over each step
        states[-1, 6] = states[-2, 6] if len(states) > 1 else 1.0
        codes = motion.label(motion.from_states(states), reference.fps, reference.q01, reference.q99,
                             method=reference.method)
        done.append(codes[:-1])
        said.append(np.stack([motion.text_to_code(m) for m in e.motions]))
    said_all, done_all = np.concatenate(said), np.concatenate(done)
    return {"exact": float((said_all == done_all).all(1).mean()), "per_axis": float((said_all == done_all).mean()),
            "steps": int(len(said_all))}


class MetaWorldEvaluator:
    """big_vision-style evaluator: ``run(policy)`` yields ``(name, value)``; ``last`` keeps the full result."""

    def __init__(self, config: EvalConfig, *, motion_reference: MotionReference | None = None,
                 progress: bool = True, desc: str = "closed loop"):
        self.config, self.motion_reference, self.progress, self.desc = config, motion_reference, progress, desc
        self.last: EvalResult | None = None

    def run(self, policy) -> Iterator[tuple[str, float]]:
        self.last = result = evaluate(policy, self.config, progress=self.progress, desc=self.desc)
        for name, task in result.tasks.items():
            yield f"{name}/success", task.success_rate
            lo, hi = task.ci95
            yield f"{name}/ci95_lo", lo
            yield f"{name}/ci95_hi", hi
        yield "average/success", result.average
        if self.motion_reference is not None:
            agreement = motion_agreement([e for t in result.tasks.values() for e in t.episodes],
                                         self.motion_reference)
            if agreement is not None:
                yield "motion/agreement_exact", agreement["exact"]
                yield "motion/agreement_per_axis", agreement["per_axis"]
        calls = [ms for t in result.tasks.values() for e in t.episodes for ms in e.infer_ms]
        yield "infer_ms_per_step", float(np.median(calls))  # the median: the first call also compiles


def load_policy(checkpoint: str):
    """``motionvla_jax.policy.Policy.from_checkpoint`` (imported here: the policy room comes after sim)."""
    from motionvla_jax.policy import Policy

    return Policy.from_checkpoint(checkpoint)
