"""What the package knows about one dataset (``DatasetSpec``) and the pieces every standardization is built of.

A leaf of the data room: the registry's per-dataset functions (``data.registry``), the declarations of one's own
datasets (``data.declared``) and the readers (``data.sources``, ``data.lerobot``) all import it, and it imports none
of them, so a spec is built in one place and handed down. A standardization maps a raw episode to 7-D end-effector
actions ``(dxyz, drpy, gripper 1=open/0=closed)`` named ``ACTION_DIMENSIONS``, the end-effector state (or ``None``)
and the range of steps kept.
"""

from __future__ import annotations

import dataclasses
import inspect
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import numpy as np

from motionvla_jax.data import transforms as tr
from motionvla_jax.data.episode import StandardEpisode
from motionvla_jax.data.errors import EmptyEpisodeError, MissingFieldError, UnknownInputError
from motionvla_jax.data.steps import StepTable

ACTION_DIMENSIONS = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper")


class Standardized(NamedTuple):
    actions: np.ndarray  # float32 [T', 7]
    states: np.ndarray | None  # float32 [T', 7] (xyz, extrinsic-xyz euler, gripper command) or None
    keep: slice  # which raw steps the rows above belong to (Bridge drops its first and last step)


StandardizeFn = Callable[[StepTable], Standardized]


@dataclasses.dataclass(frozen=True)
class DatasetSpec:
    """What the package knows about one registered dataset."""

    name: str
    versions: tuple[str, ...]  # release versions, newest first; DATA_DIR/NAME/VERSION
    fps: float
    image_key: str  # primary camera, a step feature path
    instruction_key: str  # step feature path of the language instruction
    standardize_fn: StandardizeFn
    action_encoding: str = "EEF_POS"
    notes: str = ""
    # The motion labeler's input by default: "states" labels the realized end-effector path where the episode
    # records it (else the actions); "actions" the standardized actions (Bridge: they are its state deltas).
    motion_signal: str = "states"
    # Declared datasets (data/declared.py): "rlds" or "lerobot" storage, the declaration file, its text (part of
    # the cache keys) and a check of the declaration against the dataset's own features, run when it is opened.
    source_format: str = "rlds"
    declaration: str | None = None
    fingerprint: str = ""
    check_features: Callable[..., None] | None = None
    # Optional model inputs: the wrist camera (a step image feature) and the raw proprio vector the model's state
    # token sees (a step vector feature, normalized with its own q01/q99 in data.stats); None = not recorded.
    wrist_image_key: str | None = None
    proprio_key: str | None = None
    # Standardized action dimensions (0..5: dx dy dz droll dpitch dyaw) the robot never commands, e.g. the rotation
    # of an xyz-only arm: a constant there is expected, so the statistics' narrow-range warning leaves them out.
    unused_action_dims: tuple[int, ...] = ()

    def __post_init__(self):
        if not self.name or not self.versions:
            raise ValueError(f"DatasetSpec {self.name!r}: name and at least one version are required")
        if not self.fps > 0:
            raise ValueError(f"DatasetSpec {self.name!r}: fps must be positive, got {self.fps}")
        if not callable(self.standardize_fn):
            raise ValueError(f"DatasetSpec {self.name!r}: standardize_fn must be callable")
        if self.motion_signal not in ("states", "actions"):
            raise ValueError(f"DatasetSpec {self.name!r}: motion_signal must be 'states' or 'actions', got "
                             f"{self.motion_signal!r}")
        if not all(isinstance(d, int) and 0 <= d < 6 for d in self.unused_action_dims):
            raise ValueError(f"DatasetSpec {self.name!r}: unused_action_dims are indices 0..5 (the gripper is never "
                             f"normalized), got {self.unused_action_dims}")

    def standardize(self, raw_episode: Mapping[str, Any], episode: int | str, *, wrist: bool = False) -> StandardEpisode:
        """Raw tfds episode -> ``StandardEpisode``. Raises a ``DataError`` subclass on bad content.

        The proprio vector is read wherever the spec names one (it is small; the statistics need it); the wrist
        camera only with ``wrist=True`` (``UnknownInputError`` if the spec has none)."""
        steps = StepTable(raw_episode, dataset=self.name, episode=episode)
        out = self.standardize_fn(steps)
        kept = range(len(steps))[out.keep]
        if len(kept) == 0:
            raise EmptyEpisodeError(f"no steps left of {len(steps)} after standardization", dataset=self.name,
                                    episode=episode, field="steps")
        images = steps.images(self.image_key)[out.keep]
        instruction = steps.text(kept[0], self.instruction_key)
        if not instruction.strip():
            raise MissingFieldError("language instruction is empty", dataset=self.name, episode=episode,
                                    step=kept[0], field=self.instruction_key)
        wrist_images = None
        if wrist:
            wrist_images = steps.images(self.require_key("wrist_image_key"))[out.keep]
        proprio = None
        if self.proprio_key is not None:
            first = np.asarray(steps.raw(0, self.proprio_key))
            proprio = steps.array(self.proprio_key, first.shape).reshape(len(steps), -1)[out.keep]
        return StandardEpisode(dataset=self.name, episode=episode, instruction=instruction, images=images,
                               actions=out.actions, states=out.states, fps=self.fps, wrist_images=wrist_images,
                               proprio=proprio)

    def require_key(self, field: str) -> str:
        """``wrist_image_key`` / ``proprio_key`` of a dataset a config needs it from; one clear line otherwise."""
        key = getattr(self, field)
        if key is None:
            what = {"wrist_image_key": "wrist camera", "proprio_key": "proprio state"}[field]
            where = (f"add \"{field}\" to its declaration {self.declaration}" if self.declaration
                     else "it records none in the registry")
            raise UnknownInputError(f"dataset {self.name!r}: the config uses a {what} but the dataset has no "
                                    f"{field} ({where}; docs/own_data.md)")
        return key

    def source_fingerprint(self) -> str:
        """Source text of the standardization (function + shared helpers), part of the statistics cache key."""
        import sys

        fn = self.standardize_fn
        # A declared dataset's standardization is a picklable object whose behaviour lives in its whole module.
        fn_source = inspect.getsource(fn) if inspect.isfunction(fn) else inspect.getsource(inspect.getmodule(type(fn)))
        parts = [fn_source, inspect.getsource(tr), inspect.getsource(sys.modules[StepTable.__module__])]
        # A LeRobot declaration's fingerprint starts with the reader's source (declared.parse).
        return "".join(parts) + self.fingerprint + f"|proprio_key={self.proprio_key}"


ALL = slice(None)


def cat(*parts: np.ndarray) -> np.ndarray:
    """Column blocks ``[T, k_i]`` side by side as one float32 ``[T, sum k_i]``."""
    return np.concatenate([np.asarray(p, dtype=np.float32).reshape(len(p), -1) for p in parts], axis=1)


def ee_state(xyz: np.ndarray, euler: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """The standard end-effector state ``(xyz, extrinsic-xyz euler, gripper command)`` ``[T, 7]``."""
    return cat(xyz, euler, actions[:, 6:7])
