"""Public entry points: one episode (`label`), a padded batch (`label_batch`), and state paths (`from_states`)."""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

from motionvla_jax.motion.adaptive import adaptive_codes
from motionvla_jax.motion.config import AdaptiveConfig, FixedConfig
from motionvla_jax.motion.errors import MotionInputError, where
from motionvla_jax.motion.fixed import fixed_codes
from motionvla_jax.motion.normalize import check_stats
from motionvla_jax.motion.rotation import rotation_steps

Method = Literal["adaptive", "fixed"]
ACTION_DIMS = 7
_FIELDS = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper")


def check_fps(fps, source: str | None = None) -> float:
    try:
        value = float(fps)
    except (TypeError, ValueError):
        raise MotionInputError(f"{where(source, field='fps')}: not a number: {fps!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise MotionInputError(f"{where(source, field='fps')}: the control frequency must be > 0 Hz, got {fps!r}")
    return value


def check_finite(actions: np.ndarray, lengths: np.ndarray, source: str | None, first_episode: int = 0,
                 field: str = "actions") -> None:
    """Raise on the first NaN/inf inside the real steps of a padded [B, T, 7] batch."""
    with np.errstate(all="ignore"):
        if np.isfinite(actions.sum()):  # fast path: no NaN/inf anywhere (an overflow only means a closer look)
            return
    valid = np.arange(actions.shape[1])[None, :] < lengths[:, None]
    bad = np.argwhere(~np.isfinite(actions) & valid[..., None])
    if bad.size:
        b, t, d = (int(v) for v in bad[0])
        raise MotionInputError(f"{where(source, first_episode + b, t, field)}: value {actions[b, t, d]} of "
                               f"dimension {d} ({_FIELDS[d]}) is not finite")


def _as_batch(actions, lengths, source: str | None, first_episode: int) -> tuple[np.ndarray, np.ndarray]:
    arr = np.asarray(actions)
    if arr.ndim != 3 or arr.shape[-1] != ACTION_DIMS:
        raise MotionInputError(f"{where(source, field='actions')}: expected shape [B, T, 7], got {arr.shape}")
    if not np.issubdtype(arr.dtype, np.number):
        raise MotionInputError(f"{where(source, field='actions')}: expected numbers, got dtype {arr.dtype}")
    lens = np.asarray(lengths)
    if lens.shape != (arr.shape[0],) or not np.issubdtype(lens.dtype, np.integer):
        raise MotionInputError(f"{where(source, field='lengths')}: expected {arr.shape[0]} integers, got "
                               f"shape {lens.shape} dtype {lens.dtype}")
    lens = lens.astype(np.int64)
    bad = np.flatnonzero((lens < 1) | (lens > arr.shape[1]))
    if bad.size:
        b = int(bad[0])
        raise MotionInputError(f"{where(source, first_episode + b, field='lengths')}: length {lens[b]} is outside "
                               f"1..{arr.shape[1]}"
                               + (" (an empty episode)" if lens[b] == 0 else ""))
    check_finite(arr, lens, source, first_episode)
    # float32 stays float32: the adaptive labeler computes in float32, the fixed one converts to float64.
    return (arr if arr.dtype in (np.float32, np.float64) else arr.astype(np.float64)), lens


def label_batch(actions, lengths, fps, q01=None, q99=None, *, method: Method = "adaptive",
                config: AdaptiveConfig | FixedConfig | None = None, source: str | None = None,
                first_episode: int = 0) -> np.ndarray:
    """int8 [B, T, 6] motion codes of a padded batch of episodes `actions[B, T, 7]` with `lengths[B]`.

    Steps at or past an episode's length get zero codes. `q01`/`q99` are the dataset's per-dimension
    statistics (needed by the adaptive method; the fixed baseline works in raw units and ignores them).
    `source` and `first_episode` (the index of row 0) only make error messages name the file and episode.
    """
    arr, lens = _as_batch(actions, lengths, source, first_episode)
    if method == "adaptive":
        config = AdaptiveConfig() if config is None else config
        if not isinstance(config, AdaptiveConfig):
            raise TypeError(f"method 'adaptive' needs an AdaptiveConfig, got {type(config).__name__}")
        rate = check_fps(fps, source)
        if q01 is None or q99 is None:
            raise MotionInputError(f"{where(source, field='stats')}: the adaptive method needs q01 and q99")
        lo, hi = check_stats(q01, q99, source or "stats")
        return adaptive_codes(arr, lens, rate, lo, hi, config)
    if method == "fixed":
        config = FixedConfig() if config is None else config
        if not isinstance(config, FixedConfig):
            raise TypeError(f"method 'fixed' needs a FixedConfig, got {type(config).__name__}")
        return fixed_codes(arr, lens, config)
    raise ValueError(f"method must be 'adaptive' or 'fixed', got {method!r}")


def label(actions, fps, q01=None, q99=None, *, method: Method = "adaptive",
          config: AdaptiveConfig | FixedConfig | None = None, source: str | None = None,
          episode: int | None = None) -> np.ndarray:
    """int8 [T, 6] motion codes of one episode of standardized actions [T, 7] (see `label_batch`)."""
    arr = np.asarray(actions)
    if arr.ndim != 2 or arr.shape[-1] != ACTION_DIMS:
        raise MotionInputError(f"{where(source, episode, field='actions')}: expected shape [T, 7], got {arr.shape}")
    if arr.shape[0] == 0:
        raise MotionInputError(f"{where(source, episode, field='actions')}: the episode is empty")
    return label_batch(arr[None], np.array([arr.shape[0]]), fps, q01, q99, method=method, config=config,
                       source=source, first_episode=0 if episode is None else episode)[0]


def from_states(states, *, source: str | None = None, episode: int | None = None) -> np.ndarray:
    """Action-like float32 [T, 7] from an end-effector state path [T, 7] (x, y, z, roll, pitch, yaw, gripper).

    Row t holds s[t+1] - s[t] for the six pose dims (zero on the last row: nothing happens after the last
    state) and the gripper state s[t] itself, so the labelers see the state path as its own actions.
    Angles are differenced on the circle (wrapped to [-pi, pi)).
    """
    arr = np.asarray(states, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[-1] != ACTION_DIMS:
        raise MotionInputError(f"{where(source, episode, field='states')}: expected shape [T, 7], got {arr.shape}")
    if arr.shape[0] == 0:
        raise MotionInputError(f"{where(source, episode, field='states')}: the episode is empty")
    bad = np.argwhere(~np.isfinite(arr))
    if bad.size:
        t, d = (int(v) for v in bad[0])
        raise MotionInputError(f"{where(source, episode, t, 'states')}: dimension {d} is not finite")
    out = np.zeros(arr.shape, dtype=np.float64)
    out[:-1, :6] = np.diff(arr[:, :6], axis=0)
    out[:-1, 3:6] = (out[:-1, 3:6] + np.pi) % (2 * np.pi) - np.pi
    out[:, 6] = arr[:, 6]
    return out.astype(np.float32)


def state_signal(eef_pos, actions, eef_euler=None, *, source: str | None = None,
                 episode: int | None = None) -> np.ndarray:
    """The labeler's input for an episode recorded with its end-effector path: action-like float32 [T, 7].

    eef_pos [T, 3] (base frame) gives the translation as the realized steps pos[t+1] - pos[t]; eef_euler [T, 3]
    (extrinsic xyz, radians), when given, the rotation as the base-frame rotation vector of each step
    (`rotation.rotation_steps`: unlike euler differences it stays the base-frame roll/pitch/yaw rate at any pose);
    without it the rotation columns are the actions' own (rotation words then come from the commands). The
    gripper is the actions' command column. The last row has no realized step (zero); the labelers'
    `continue_last` gives the last step the code of the step before it.
    """
    acts = np.asarray(actions)
    pos = np.asarray(eef_pos)
    if acts.ndim != 2 or acts.shape[-1] != ACTION_DIMS:
        raise MotionInputError(f"{where(source, episode, field='actions')}: expected shape [T, 7], got {acts.shape}")
    for name, arr in (("eef_pos", pos), ("eef_euler", eef_euler)):
        if arr is not None and np.shape(arr) != (len(acts), 3):
            raise MotionInputError(f"{where(source, episode, field=name)}: expected shape [{len(acts)}, 3] like "
                                   f"'actions', got {np.shape(arr)}")
    states = np.concatenate([pos, np.zeros_like(pos), acts[:, 6:7]], axis=1)
    out = from_states(states, source=source, episode=episode)  # checks the path and differences the position
    if eef_euler is None:
        out[:, 3:6] = acts[:, 3:6]
    else:
        euler = np.asarray(eef_euler, dtype=np.float64)
        bad = np.argwhere(~np.isfinite(euler))
        if bad.size:
            t, d = (int(v) for v in bad[0])
            raise MotionInputError(f"{where(source, episode, t, 'eef_euler')}: dimension {d} is not finite")
        out[:-1, 3:6] = rotation_steps(euler)
    return out
