"""The experiment's settings and output layout: ``ExperimentConfig``, its modes (``PRESETS``) and ``Layout``.

Its own module so that the runner (``metaworld``) and the report (``report``) both import it and neither imports
the other: one-way imports, no circle.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

from motionvla_jax.sim import metaworld_env as mw

ARMS = ("motion_pretrain", "from_scratch", "action_only", "raw_motion")
BASELINE = "action_only"  # the row the paper's delta is taken against ("w/o motion")
ARM_LABELS = {"motion_pretrain": "motion pretraining (stage 1 + 2)", "from_scratch": "stage 2 only (from scratch)",
              "action_only": "w/o motion (action only)", "raw_motion": "raw motion (fixed-threshold stage 1)"}
HELDOUT_SEED = 900_000  # demonstrations for offline motion accuracy: disjoint from training (0...) and eval blocks


class ExperimentError(ValueError):
    """A bad experiment setting, one line naming it."""


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    mode: str
    source_tasks: tuple[str, ...]
    target_tasks: tuple[str, ...]
    source_episodes: int  # demonstrations per source task (stage 1)
    target_episodes: int  # demonstrations per target task (stage 2): few
    heldout_episodes: int  # expert demonstrations per target task for the offline motion accuracy
    stage1_steps: int
    stage2_steps: int  # the same for every arm
    eval_episodes: int  # closed-loop initial states per target task
    eval_max_steps: int  # policy steps per episode (10 Hz)
    image_size: int = 64  # rendered and stored
    model_image_size: int = 56  # what the tiny model sees (its ViTs' patch grid: 8 x 8 patches of 7 px)
    batch_size: int = 8
    lr: float = 3e-3
    # The proprio token (hand xyz, orientation, finger opening; VLAConfig.state_dim) for every arm. Off by default:
    # the paper's models see the image and the instruction only.
    state: bool = False
    arms: tuple[str, ...] = ("motion_pretrain", "from_scratch", "action_only")
    server_arm: str | None = None  # this arm is evaluated through the websocket server + openpi client
    seed: int = 0  # init seed of every arm and first data seed

    def __post_init__(self):
        mw.check_tasks(self.source_tasks + self.target_tasks)
        for name in ("source_episodes", "target_episodes", "stage1_steps", "stage2_steps", "eval_episodes",
                     "eval_max_steps", "batch_size", "model_image_size"):
            if int(getattr(self, name)) < 1:
                raise ExperimentError(f"experiment {self.mode}: {name} must be >= 1, got {getattr(self, name)}")
        if self.heldout_episodes < 0:
            raise ExperimentError(f"experiment {self.mode}: heldout_episodes must be >= 0")
        unknown = [a for a in self.arms if a not in ARMS]
        if unknown or BASELINE not in self.arms or len(set(self.arms)) != len(self.arms):
            raise ExperimentError(f"experiment arms {self.arms}: each one of {ARMS}, once, including {BASELINE}")
        if self.server_arm is not None and self.server_arm not in self.arms:
            raise ExperimentError(f"server_arm {self.server_arm!r} is not one of the arms {self.arms}")

    def replace(self, **changes) -> ExperimentConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any], *, source: str = "experiment config") -> ExperimentConfig:
        """The inverse of ``to_dict``; an unknown key or a bad value is one line naming ``source`` and the field."""
        from motionvla_jax.config_io import from_dict

        try:
            return from_dict(cls, data, source=source)
        except ValueError as err:
            raise ExperimentError(str(err)) from None


# faucet-close pairs with faucet-open among the sources (the same object, the opposite motion), as drawer-close
# with drawer-open and button-press-topdown with button-press.
_TARGETS = ("drawer-close-v3", "button-press-topdown-v3", "handle-press-v3", "faucet-close-v3")
_SOURCES = ("drawer-open-v3", "door-close-v3", "button-press-v3", "window-close-v3", "faucet-open-v3",
            "coffee-button-v3")

PRESETS: dict[str, ExperimentConfig] = {
    # CI: data for 2 tasks, a few steps of each stage, one evaluation episode; the whole report is written.
    "ci": ExperimentConfig(mode="ci", source_tasks=_SOURCES[:1], target_tasks=_TARGETS[:1], source_episodes=2,
                           target_episodes=2, heldout_episodes=1, stage1_steps=2, stage2_steps=2, eval_episodes=1,
                           eval_max_steps=3, image_size=32, model_image_size=28, batch_size=8),
    # The README's main job (`motionvla demo`): minutes on 2 cores.
    "quick": ExperimentConfig(mode="quick", source_tasks=_SOURCES[:3], target_tasks=_TARGETS[:2],
                              source_episodes=8, target_episodes=4, heldout_episodes=2, stage1_steps=40,
                              stage2_steps=40, eval_episodes=3, eval_max_steps=20, model_image_size=28,
                              server_arm="action_only"),
    # The real measurement: about an hour on 2 cores.
    "full": ExperimentConfig(mode="full", source_tasks=_SOURCES, target_tasks=_TARGETS, source_episodes=30,
                             target_episodes=10, heldout_episodes=3, stage1_steps=600, stage2_steps=1000,
                             eval_episodes=20, eval_max_steps=mw.MAX_POLICY_STEPS, arms=ARMS,
                             server_arm="action_only"),
}


def preset(mode: str) -> ExperimentConfig:
    if mode not in PRESETS:
        raise ExperimentError(f"unknown experiment mode {mode!r}; known: {', '.join(PRESETS)}")
    return PRESETS[mode]


def load(path: str | os.PathLike) -> ExperimentConfig:
    """An experiment from a JSON file of ``ExperimentConfig``'s fields (``configs/experiment/metaworld-*.json``);
    a problem is one line naming the file."""
    from motionvla_jax.atomic import read_json

    return ExperimentConfig.from_dict(read_json(path, error=ExperimentError), source=str(path))


# ---- paths -----------------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Layout:
    out: Path

    @property
    def source(self) -> Path:
        return self.out / "data" / "source"

    @property
    def target(self) -> Path:
        return self.out / "data" / "target"

    @property
    def heldout(self) -> Path:
        return self.out / "data" / "heldout"

    def run(self, name: str) -> Path:
        return self.out / "runs" / name

    def eval(self, arm: str) -> Path:
        return self.out / "eval" / f"{arm}.json"

    def frames(self, arm: str) -> Path:
        return self.out / "eval" / f"{arm}_frames.npz"
