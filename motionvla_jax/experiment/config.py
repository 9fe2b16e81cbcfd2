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

ARMS = ("motion_pretrain", "action_pretrain", "from_scratch", "action_only", "raw_motion", "motion_drop")
BASELINE = "action_only"  # the row the paper's delta is taken against ("w/o motion")
RIVAL = "action_pretrain"  # the paper's other pretraining: actions only on the same sources
ARM_LABELS = {"motion_pretrain": "motion pretraining (stage 1 + 2)",
              "action_pretrain": "action pretraining (stage 1 + 2, no motion)",
              "from_scratch": "stage 2 only (from scratch)",
              "action_only": "w/o motion (action only)", "raw_motion": "raw motion (fixed-threshold stage 1)",
              "motion_drop": "motion pretraining, motion turn dropped in stage 2"}
# Per arm: (stage-1 run, its data stage, motion labeler) or None, and the stage-2 data stage. The stage decides the
# loss mask (tokens.prompt): "pretrain" = motion only, "finetune" = motion + action, "action_only" = actions only.
STAGE1 = {"motion_pretrain": ("stage1_adaptive", "pretrain", "adaptive"),
          "motion_drop": ("stage1_adaptive", "pretrain", "adaptive"),
          "raw_motion": ("stage1_fixed", "pretrain", "fixed"),
          "action_pretrain": ("stage1_action", "action_only", "adaptive")}
STAGE2 = {"motion_pretrain": "finetune", "motion_drop": "finetune", "raw_motion": "finetune",
          "from_scratch": "finetune", "action_pretrain": "action_only", "action_only": "action_only"}
SOURCES = ("uniform", "discrepant")  # stage-1 data: one robot convention, or several (sim.robots.DISCREPANT)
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
    # Stage-1 sources recorded by one robot convention ("uniform": metaworld_v3) or by the three of
    # sim.robots.DISCREPANT (rate, units, axes, gripper), each its own declared dataset. Targets keep one convention.
    sources: str = "uniform"
    seeds: int = 1  # training seeds (seed, seed + 1, ...) of each arm in seeded_arms; the other arms get one
    seeded_arms: tuple[str, ...] = ("motion_pretrain", "action_pretrain", "action_only")
    motion_drop_rate: float = 0.5  # the motion_drop arm's stage 2: this share of samples without the motion turn
    # Arms that speak motion are evaluated a second time decoding the action without the motion text.
    skip_motion_eval: tuple[str, ...] = ("motion_drop",)
    steer_episodes: int = 0  # initial states per target task for the motion-steering check (0 = none)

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
        if self.sources not in SOURCES:
            raise ExperimentError(f"experiment sources must be one of {SOURCES}, got {self.sources!r}")
        if self.seeds < 1 or any(a not in ARMS for a in self.seeded_arms + self.skip_motion_eval):
            raise ExperimentError(f"experiment seeds must be >= 1 and seeded_arms / skip_motion_eval arms of {ARMS}")
        if any(STAGE2[a] != "finetune" for a in self.skip_motion_eval):
            raise ExperimentError(f"skip_motion_eval {self.skip_motion_eval}: only arms that speak motion can skip it")
        if not 0.0 <= self.motion_drop_rate < 1.0:
            raise ExperimentError(f"motion_drop_rate must be in [0, 1), got {self.motion_drop_rate}")
        if self.steer_episodes < 0:
            raise ExperimentError(f"steer_episodes must be >= 0, got {self.steer_episodes}")

    def seeds_of(self, arm: str) -> tuple[int, ...]:
        """The training seeds of ``arm``: ``seeds`` of them for a seeded arm, else the first."""
        count = self.seeds if arm in self.seeded_arms else 1
        return tuple(range(self.seed, self.seed + count))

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
    # CI: data for 3 tasks (two source robots), a few steps of each stage, one evaluation episode, two seeds of the
    # baseline; the whole report (seed aggregate, paired comparisons, skip-motion and steering) is written.
    "ci": ExperimentConfig(mode="ci", source_tasks=_SOURCES[:2], target_tasks=_TARGETS[:1], source_episodes=2,
                           target_episodes=2, heldout_episodes=1, stage1_steps=2, stage2_steps=2, eval_episodes=1,
                           eval_max_steps=3, image_size=32, model_image_size=28, batch_size=8,
                           arms=("motion_pretrain", "action_pretrain", "action_only", "motion_drop"),
                           sources="discrepant", seeds=2, seeded_arms=("action_only",), steer_episodes=1),
    # The README's main job (`motionvla demo`): under 10 minutes on 2 cores; two arms, one seed.
    "quick": ExperimentConfig(mode="quick", source_tasks=_SOURCES[:3], target_tasks=("handle-press-v3",
                                                                                   "drawer-close-v3"),
                              source_episodes=8, target_episodes=4, heldout_episodes=2, stage1_steps=150,
                              stage2_steps=150, eval_episodes=4, eval_max_steps=40, model_image_size=28,
                              arms=("motion_pretrain", "action_only"), server_arm="action_only",
                              skip_motion_eval=()),
    # The real measurement: about 2 hours on 2 cores. Every arm; 3 seeds of the two pretrainings and w/o motion;
    # stage-1 sources from three robots that disagree (rate, units, axes, gripper).
    "full": ExperimentConfig(mode="full", source_tasks=_SOURCES, target_tasks=_TARGETS, source_episodes=30,
                             target_episodes=10, heldout_episodes=3, stage1_steps=400, stage2_steps=800,
                             eval_episodes=20, eval_max_steps=mw.MAX_POLICY_STEPS, arms=ARMS,
                             server_arm="action_only", sources="discrepant", seeds=3, steer_episodes=5),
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
    """Where everything lands under ``OUT``. Runs and evaluations are per arm and seed; those that depend on the
    stage-1 sources (a stage-1 run, an arm that starts from one) sit under ``discrepant/`` for those sources, so
    one ``OUT`` holds both and the arms without stage 1 are shared."""

    out: Path
    sources: str = "uniform"

    @property
    def source(self) -> Path:
        return self.out / "data" / ("source" if self.sources == "uniform" else "source_discrepant")

    @property
    def target(self) -> Path:
        return self.out / "data" / "target"

    @property
    def heldout(self) -> Path:
        return self.out / "data" / "heldout"

    def _prefix(self, name: str) -> Path:
        depends = name in STAGE1 or name in {run for run, _, _ in STAGE1.values()}
        return Path("discrepant") / name if depends and self.sources == "discrepant" else Path(name)

    def run(self, name: str, seed: int = 0) -> Path:
        """The training workdir of a stage-1 run or an arm's stage 2, for one seed."""
        prefix = self._prefix(name)
        return self.out / "runs" / prefix.parent / f"{prefix.name}-seed{seed}"

    def eval_dir(self, arm: str, seed: int = 0) -> Path:
        return self.out / "eval" / self._prefix(arm) / f"seed{seed}"

    def eval(self, arm: str, seed: int = 0, variant: str = "") -> Path:
        """One arm and seed's ``results.json`` (``variant`` "skip_motion": decoded without the motion text)."""
        return self.eval_dir(arm, seed) / (f"results_{variant}.json" if variant else "results.json")

    def frames(self, arm: str, seed: int = 0) -> Path:
        return self.eval_dir(arm, seed) / "frames.npz"

    def steer(self, arm: str, seed: int = 0) -> Path:
        return self.eval_dir(arm, seed) / "steer.json"
