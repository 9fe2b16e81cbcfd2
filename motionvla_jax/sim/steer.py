"""Motion you can steer: force a direction word through the policy's motion override and see where the hand goes.

For each initial state, the policy first drives ``warmup`` steps on its own (so the hand is where its task takes
it), then for ``steps`` more steps every call gets the same forced motion phrase ("move up", "move left", ...)
instead of the one it would say (``Policy.infer(..., motion=WORD)``: the action is decoded conditioned on it).
A step *follows* the word when the hand's displacement over it, in the standard frame (+x forward, +y left, +z up),
points the word's way along its axis by more than ``min_move_m`` and that axis carries the largest share of the
displacement. The same count on free-running steps from the same states (no override) is the base rate: how often
the hand goes that way anyway.

Pure counting lives in ``follows``; ``steer`` runs the closed loop (``sim.evaluate.run_episode`` style, one
environment per task).
"""

from __future__ import annotations

import dataclasses
import sys

import numpy as np

from motionvla_jax.sim import metaworld_env as mw

# word -> (axis, sign) in the standard frame
WORDS: dict[str, tuple[int, int]] = {"move forward": (0, 1), "move backward": (0, -1), "move left": (1, 1),
                                     "move right": (1, -1), "move up": (2, 1), "move down": (2, -1)}


@dataclasses.dataclass(frozen=True)
class SteerConfig:
    tasks: tuple[str, ...]
    episodes: int = 5  # initial states per task
    warmup: int = 3  # free policy steps before the forcing starts
    steps: int = 6  # forced steps per word
    words: tuple[str, ...] = tuple(WORDS)
    min_move_m: float = 0.002  # a step must move the hand at least this far along the word's axis
    image_size: int = 64
    seed: int = mw.EVAL_SEED

    def __post_init__(self):
        object.__setattr__(self, "tasks", mw.check_tasks(self.tasks))
        unknown = [w for w in self.words if w not in WORDS]
        if unknown:
            raise mw.SimError(f"steering words {unknown}: each one of {', '.join(WORDS)}")
        if self.episodes < 1 or self.steps < 1 or self.warmup < 0:
            raise mw.SimError("steering needs episodes >= 1, steps >= 1 and warmup >= 0")


def follows(positions: np.ndarray, axis: int, sign: int, min_move_m: float) -> np.ndarray:
    """bool [T]: whether each step of a hand path ``positions`` [T + 1, 3] moved the word's way (see module)."""
    d = np.diff(np.asarray(positions, np.float64), axis=0)
    along = sign * d[:, axis]
    return (along > min_move_m) & (np.abs(d[:, axis]) >= np.abs(d).max(axis=1))


def _rollout(env, init, policy, instruction: str, warmup: int, steps: int, word: str | None) -> np.ndarray:
    """Hand xyz [steps + 1, 3] over the forced (or free, ``word=None``) steps after ``warmup`` free ones."""
    from motionvla_client.images import jpeg_roundtrip

    env.reset(init)
    positions = []
    for t in range(warmup + steps):
        if t >= warmup:
            positions.append(env.hand_state()[:3])
        image = jpeg_roundtrip(env.render(), quality=90)
        extra = {"state": env.hand_state()} if getattr(policy, "state_dim", 0) else {}
        forced = {"motion": word} if word is not None and t >= warmup else {}
        env.act(np.asarray(policy.infer(image, instruction, **forced, **extra).action, np.float32))
        if env.done:
            break
    positions.append(env.hand_state()[:3])
    return np.stack(positions)


def steer(policy, config: SteerConfig, *, progress: bool = True) -> dict:
    """``{"words": {WORD: {"followed", "base_rate", "steps", "mean_move_mm"}}, "config": ...}``: per word, the
    share of forced steps that moved the hand that way, the share of free steps that did, and the mean
    displacement along the word's axis under the word (mm per step, signed the word's way)."""
    from tqdm import tqdm

    counts = {w: {"followed": 0, "base": 0, "steps": 0, "free_steps": 0, "move": 0.0} for w in config.words}
    bar = tqdm(total=len(config.tasks) * config.episodes * (len(config.words) + 1), desc="steer", unit="rollout",
               disable=not progress, file=sys.stderr, dynamic_ncols=True)
    for task in config.tasks:
        with mw.MetaWorldEnv(task, image_size=config.image_size) as env:
            for init in mw.initial_states(task, config.seed, config.episodes):
                free = _rollout(env, init, policy, mw.TASKS[task], config.warmup, config.steps, None)
                bar.update(1)
                for word in config.words:
                    axis, sign = WORDS[word]
                    path = _rollout(env, init, policy, mw.TASKS[task], config.warmup, config.steps, word)
                    c = counts[word]
                    c["followed"] += int(follows(path, axis, sign, config.min_move_m).sum())
                    c["steps"] += len(path) - 1
                    c["move"] += float(sign * np.diff(path[:, axis]).sum())
                    c["base"] += int(follows(free, axis, sign, config.min_move_m).sum())
                    c["free_steps"] += len(free) - 1
                    bar.update(1)
    bar.close()
    words = {w: {"followed": c["followed"] / max(c["steps"], 1), "base_rate": c["base"] / max(c["free_steps"], 1),
                 "steps": c["steps"], "mean_move_mm": 1000 * c["move"] / max(c["steps"], 1)}
             for w, c in counts.items()}
    return {"words": words, "config": {k: list(v) if isinstance(v, tuple) else v
                                       for k, v in dataclasses.asdict(config).items()}}
