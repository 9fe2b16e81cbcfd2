"""`StepTable`: typed, checked access to the per-step features of one raw RLDS episode."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import warnings

import numpy as np

from motionvla_jax.data.errors import EmptyEpisodeError, MissingFieldError, NonFiniteError, ShapeError
from motionvla_jax.motion.magnitude import first_unrepresentable


class IntegerFeatureWarning(UserWarning):
    """A numeric feature stored as integers that is read as float32 (said once per dataset and feature)."""


def schema_dtype(dataset: str, path: str) -> str | None:
    """The dtype the public release declares for step feature ``path`` ("action/world_vector"), if known."""
    from motionvla_jax.data.schemas import RAW_SCHEMAS

    node = RAW_SCHEMAS.get(dataset, {}).get("steps")
    for key in path.split("/"):
        if not isinstance(node, dict) or key not in node:
            return None
        node = node[key]
    if isinstance(node, tuple) and node and node[0] in ("tensor", "scalar"):
        return node[-1]
    return None


class StepTable:
    """The ``steps`` of one raw episode (a sequence of nested step dicts), read one feature path at a time.

    Every accessor checks presence and shape and raises a ``DataError`` subclass naming dataset, episode, step and
    the feature path (``"observation/state"``) that was bad.
    """

    def __init__(self, raw_episode: Mapping[str, Any], *, dataset: str, episode: int | str):
        self.dataset = dataset
        self.episode = episode
        if "steps" not in raw_episode:
            raise MissingFieldError("episode has no 'steps'", dataset=dataset, episode=episode, field="steps")
        self.steps: Sequence[Mapping[str, Any]] = raw_episode["steps"]
        self.metadata: Mapping[str, Any] = raw_episode.get("episode_metadata", {}) or {}
        if len(self.steps) == 0:
            raise EmptyEpisodeError("episode has no steps", dataset=dataset, episode=episode, field="steps")

    def __len__(self) -> int:
        return len(self.steps)

    def _where(self, step: int | None, path: str) -> dict:
        return dict(dataset=self.dataset, episode=self.episode, step=step, field=path)

    def raw(self, step: int, path: str) -> Any:
        """The value at ``path`` ("a/b/c") in step ``step``."""
        node: Any = self.steps[step]
        for key in path.split("/"):
            if not isinstance(node, Mapping) or key not in node:
                raise MissingFieldError("feature is missing", **self._where(step, path))
            node = node[key]
        return node

    def has(self, path: str) -> bool:
        try:
            self.raw(0, path)
        except MissingFieldError:
            return False
        return True

    def array(self, path: str, shape: tuple[int, ...]) -> np.ndarray:
        """float32 [T, *shape] of the numeric feature at ``path`` (``shape=()`` for scalars), all finite."""
        rows = []
        for t in range(len(self.steps)):
            value = np.asarray(self.raw(t, path))
            if value.shape != shape:
                raise ShapeError(f"expected shape {shape}, got {value.shape}", **self._where(t, path))
            rows.append(value)
        values = np.stack(rows)
        if not np.issubdtype(values.dtype, np.number) or np.issubdtype(values.dtype, np.complexfloating):
            raise ShapeError(f"expected real numbers, got dtype {values.dtype}", **self._where(None, path))
        if not np.issubdtype(values.dtype, np.floating):
            declared = schema_dtype(self.dataset, path)
            if declared is not None and declared.startswith("float"):
                raise ShapeError(f"stored as {values.dtype} but the dataset's schema declares {declared}; "
                                 "the file does not match its release", **self._where(None, path))
            warnings.warn(f"dataset {self.dataset!r}: feature {path!r} is stored as {values.dtype}; "
                          "read as float32", IntegerFeatureWarning, stacklevel=2)
        flat = values.reshape(len(values), -1)
        found = first_unrepresentable(flat)  # checked before the cast: 1e308 must not turn into a quiet inf
        if found is not None:
            step, dim, what = found
            raise NonFiniteError(f"{what} in element {dim}", **self._where(step, path))
        return values.astype(np.float32)

    def text(self, step: int, path: str) -> str:
        value = self.raw(step, path)
        if isinstance(value, np.ndarray) and value.shape == ():
            value = value.item()
        if isinstance(value, bytes):
            try:
                return value.decode("utf-8")
            except UnicodeDecodeError as err:
                raise MissingFieldError(f"text is not UTF-8: {err}", **self._where(step, path)) from None
        if isinstance(value, str):
            return value
        raise ShapeError(f"expected text, got {type(value).__name__}", **self._where(step, path))

    def images(self, path: str) -> np.ndarray | tuple[bytes, ...]:
        """The image at ``path`` for every step: encoded bytes per step, or uint8 [T, H, W, 3] when decoded."""
        values = [self.raw(t, path) for t in range(len(self.steps))]
        if all(isinstance(v, bytes) for v in values):
            return tuple(values)
        frames = []
        for t, value in enumerate(values):
            value = np.asarray(value)
            if value.dtype != np.uint8 or value.ndim != 3 or value.shape[-1] != 3:
                raise ShapeError(f"expected uint8 [H, W, 3] image, got {value.dtype} {value.shape}",
                                 **self._where(t, path))
            frames.append(value)
        if len({f.shape for f in frames}) != 1:
            raise ShapeError("frames of different sizes", **self._where(None, path))
        return np.stack(frames)
