"""Named data setups of the paper, as `PipelineConfig`s, and loading them from the JSON files in `configs/data/`.

A JSON run file holds `PipelineConfig` fields (nested `augment_config`, `prompt_config` and `motion_config` as
objects); unknown keys are an error so a typo never silently falls back to a default. `data_dir` usually comes
from the command line, so files leave it out and `load_config(path, data_dir=...)` fills it in.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from motionvla_jax import motion
from motionvla_jax.data.augment import AugmentConfig
from motionvla_jax.data.pipeline_config import PipelineConfig
from motionvla_jax.tokens import PromptConfig

# The paper's stage-1 mixture: 7 OXE subsets with end-effector actions (furniture_bench and jaco_play named in the
# paper, the other five from OpenVLA's EEF-action set); ~12k trajectories; LIBERO and Bridge are held out.
OXE_PRETRAIN = (
    "furniture_bench_dataset_converted_externally_to_rlds",
    "jaco_play",
    "taco_play",
    "viola",
    "berkeley_autolab_ur5",
    "stanford_hydra_dataset_converted_externally_to_rlds",
    "austin_sailor_dataset_converted_externally_to_rlds",
)
LIBERO_SUITES = ("libero_spatial_no_noops", "libero_object_no_noops", "libero_goal_no_noops", "libero_10_no_noops")
BRIDGE = ("bridge_orig",)

_NESTED = {"augment_config": AugmentConfig, "prompt_config": PromptConfig}


def pretrain_oxe(data_dir: str, **overrides: Any) -> PipelineConfig:
    """Stage 1: motion-only targets over the 7 OXE subsets, size-balanced like OpenVLA."""
    return PipelineConfig(**{"datasets": OXE_PRETRAIN, "data_dir": data_dir, "stage": "pretrain", **overrides})


def finetune(datasets: tuple[str, ...], data_dir: str, *, with_motion: bool = True, **overrides: Any) -> PipelineConfig:
    """Stage 2 on LIBERO suites or Bridge: motion + action targets, or actions only (the "w/o motion" baseline)."""
    stage = "finetune" if with_motion else "action_only"
    return PipelineConfig(**{"datasets": tuple(datasets), "data_dir": data_dir, "stage": stage, **overrides})


def config_from_dict(fields: dict[str, Any], *, source: str = "config") -> PipelineConfig:
    """A validated `PipelineConfig` from plain JSON-like data; unknown or mistyped keys name `source`."""
    known = {f.name for f in dataclasses.fields(PipelineConfig)}
    unknown = sorted(set(fields) - known)
    if unknown:
        raise ValueError(f"{source}: unknown PipelineConfig field(s) {unknown}; known: {sorted(known)}")
    values = dict(fields)
    for name, cls in _NESTED.items():
        if isinstance(values.get(name), dict):
            values[name] = _nested(cls, values[name], f"{source}: {name}")
    if isinstance(values.get("motion_config"), dict):
        cls = motion.FixedConfig if values.get("motion_method") == "fixed" else motion.AdaptiveConfig
        values["motion_config"] = _nested(cls, values["motion_config"], f"{source}: motion_config")
    for name in ("datasets", "weights"):
        if isinstance(values.get(name), list):
            values[name] = tuple(values[name])
    try:
        return PipelineConfig(**values)
    except TypeError as err:
        raise ValueError(f"{source}: {err}") from None


def _nested(cls, fields: dict[str, Any], source: str):
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(fields) - known)
    if unknown:
        raise ValueError(f"{source}: unknown {cls.__name__} field(s) {unknown}")
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()}
    return cls(**values)


def load_config(path: str | Path, **overrides: Any) -> PipelineConfig:
    """`PipelineConfig` from a JSON run file, with `overrides` (e.g. data_dir=...) applied on top."""
    path = Path(path)
    try:
        fields = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(fields, dict):
        raise ValueError(f"{path}: expected a JSON object of PipelineConfig fields")
    fields.pop("//", None)  # a comment line
    return config_from_dict({**fields, **overrides}, source=str(path))
