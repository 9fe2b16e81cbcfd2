"""Episode files for the command line: `.npz` with `actions [N, 7]` and cumulative `episode_ends`, statistics
JSON files, and labelling many episodes in padded batches with progress."""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from motionvla_jax.motion.config import AdaptiveConfig, FixedConfig
from motionvla_jax.motion.errors import MotionInputError, where
from motionvla_jax.motion.labeler import ACTION_DIMS, check_fps, label_batch
from motionvla_jax.motion.magnitude import first_unrepresentable
from motionvla_jax.progress import progress as make_progress


class IntegerActionsWarning(UserWarning):
    """An episode file whose actions are integers (read as float64, said once)."""


@dataclass(frozen=True)
class EpisodeFile:
    """All episodes of one file, concatenated: episode i is actions[starts[i]:ends[i]]."""

    source: str
    actions: np.ndarray  # float64 [N, 7]
    ends: np.ndarray  # int64 [E], cumulative
    fps: float | None
    instructions: tuple[str, ...] | None

    @property
    def starts(self) -> np.ndarray:
        return np.concatenate([[0], self.ends[:-1]])

    def episode(self, i: int) -> np.ndarray:
        if not 0 <= i < len(self.ends):
            raise MotionInputError(f"{self.source}: no episode {i} (the file has {len(self.ends)})")
        return self.actions[self.starts[i]:self.ends[i]]


def check_episode_ends(ends, total: int, source: str) -> np.ndarray:
    """Cumulative episode ends: integers, strictly increasing (no empty episode), the last equal to `total`."""
    arr = np.asarray(ends)
    if arr.ndim != 1 or arr.size == 0 or not np.issubdtype(arr.dtype, np.integer):
        raise MotionInputError(f"{where(source, field='episode_ends')}: expected a non-empty 1-D integer array, "
                               f"got shape {arr.shape} dtype {arr.dtype}")
    arr = arr.astype(np.int64)
    steps = np.diff(np.concatenate([[0], arr]))
    bad = np.flatnonzero(steps <= 0)
    if bad.size:
        i = int(bad[0])
        previous = 0 if i == 0 else int(arr[i - 1])
        what = "is empty" if steps[i] == 0 else f"ends at {arr[i]}, before the previous end {previous}"
        raise MotionInputError(f"{where(source, i, field='episode_ends')}: episode {what} "
                               "(episode_ends must be strictly increasing)")
    if arr[-1] != total:
        raise MotionInputError(f"{where(source, len(arr) - 1, field='episode_ends')}: the last end is {arr[-1]} "
                               f"but 'actions' has {total} steps")
    return arr


SIGNALS = ("actions", "states")


def load_episode_file(path: str | Path, signal: str = "actions") -> EpisodeFile:
    """Read and validate an episode `.npz`; one episode when `episode_ends` is absent.

    signal "states": the file also holds the realized end-effector path, `eef_pos [N, 3]` (metres, base frame)
    and optionally `eef_euler [N, 3]` (radians); the returned `actions` are then the labeler's state signal
    (`labeler.state_signal`: the path's steps, rotation from eef_euler or else from the actions, the actions'
    gripper command).

    Every problem with the file (not a zip, truncated, object arrays, wrong shapes, NaN/inf or values too large
    to compute with) is one ``MotionInputError`` naming the file, and the episode, step and dimension where known.
    """
    path = Path(path)
    source = str(path)
    if not path.is_file():
        raise FileNotFoundError(f"{source}: no such file")
    try:
        with np.load(path, allow_pickle=False) as data:
            if not hasattr(data, "files"):
                raise MotionInputError(f"{source}: a single .npy array, not an .npz archive with 'actions'")
            fields = {name: data[name] for name in ("actions", "episode_ends", "fps", "instructions", "eef_pos",
                                                    "eef_euler") if name in data.files}
            found = sorted(data.files)
    except MotionInputError:
        raise
    except Exception as err:  # BadZipFile, EOFError, object arrays (ValueError), zlib errors, ...
        raise MotionInputError(f"{source}: not a readable .npz file ({type(err).__name__}: {err})") from None
    if "actions" not in fields:
        raise MotionInputError(f"{source}: missing field 'actions' (found {found})")
    actions = fields["actions"]
    if actions.ndim != 2 or actions.shape[1] != ACTION_DIMS or not np.issubdtype(actions.dtype, np.number) \
            or np.issubdtype(actions.dtype, np.complexfloating):
        raise MotionInputError(f"{where(source, field='actions')}: expected a numeric [N, 7] array, got shape "
                               f"{actions.shape} dtype {actions.dtype} (real numbers only)")
    if len(actions) == 0:
        raise MotionInputError(f"{where(source, 0, field='actions')}: the episode is empty")
    if not np.issubdtype(actions.dtype, np.floating):
        warnings.warn(f"{where(source, field='actions')}: stored as {actions.dtype}; read as float64 (integer "
                      "actions are usually a unit or export mistake)", IntegerActionsWarning, stacklevel=2)
    ends = check_episode_ends(fields["episode_ends"], len(actions), source) if "episode_ends" in fields else \
        np.array([len(actions)], dtype=np.int64)
    fps = check_fps(fields["fps"], source) if "fps" in fields else None
    instructions = _instructions(fields["instructions"], source) if "instructions" in fields else None
    if instructions is not None and len(instructions) != len(ends):
        raise MotionInputError(f"{where(source, field='instructions')}: {len(instructions)} instructions for "
                               f"{len(ends)} episodes")
    # NaN, inf and values so large that arithmetic on them overflows are refused alike; errors name the episode
    # and the step inside it, not the row of the concatenated array.
    refuse_unrepresentable(actions, ends, source, "actions")
    actions = actions.astype(np.float64)
    if signal == "states":
        actions = _state_signal(fields, actions, ends, source, found)
    elif signal != "actions":
        raise MotionInputError(f"{source}: signal must be one of {SIGNALS}, got {signal!r}")
    return EpisodeFile(source, actions, ends, fps, instructions)


def refuse_unrepresentable(values: np.ndarray, ends: np.ndarray, source: str, field: str) -> None:
    """One error naming the episode, the step inside it and the dimension of the first NaN/inf or too-large value
    of a concatenated [N, D] field (not the row of the concatenated array)."""
    found_bad = first_unrepresentable(values)
    if found_bad is not None:
        row, dim, what = found_bad
        i = int(np.searchsorted(ends, row, side="right"))
        start = 0 if i == 0 else int(ends[i - 1])
        raise MotionInputError(f"{where(source, i, row - start, field)}: {what} in dimension {dim}")


def _state_signal(fields: dict, actions: np.ndarray, ends: np.ndarray, source: str, found: list) -> np.ndarray:
    """The labeler's state signal of every episode of the file, from eef_pos (and eef_euler where present)."""
    from motionvla_jax.motion.labeler import state_signal

    if "eef_pos" not in fields:
        raise MotionInputError(f"{source}: --signal states needs a field 'eef_pos' [N, 3] (found {found})")
    arrays = {}
    for name in ("eef_pos", "eef_euler"):
        if name not in fields:
            continue
        arr = fields[name]
        if arr.shape != (len(actions), 3) or not np.issubdtype(arr.dtype, np.number) \
                or np.issubdtype(arr.dtype, np.complexfloating):
            raise MotionInputError(f"{where(source, field=name)}: expected a numeric [{len(actions)}, 3] array like "
                                   f"'actions', got shape {arr.shape} dtype {arr.dtype}")
        refuse_unrepresentable(arr, ends, source, name)
        arrays[name] = arr.astype(np.float64)
    out = np.empty_like(actions)
    starts = np.concatenate([[0], ends[:-1]])
    for i, (s, e) in enumerate(zip(starts, ends)):
        euler = arrays["eef_euler"][s:e] if "eef_euler" in arrays else None
        out[s:e] = state_signal(arrays["eef_pos"][s:e], actions[s:e], euler, source=source, episode=i)
    return out


def _instructions(values: np.ndarray, source: str) -> tuple[str, ...]:
    """Instruction strings; bytes (as RLDS stores text) are decoded as UTF-8, never shown as ``b'...'``."""
    values = np.asarray(values)
    if values.ndim != 1:
        raise MotionInputError(f"{where(source, field='instructions')}: expected a 1-D array of strings, got shape "
                               f"{values.shape}")
    out = []
    for i, value in enumerate(values.tolist()):
        if isinstance(value, bytes):
            try:
                value = value.decode("utf-8")
            except UnicodeDecodeError as err:
                raise MotionInputError(f"{where(source, i, field='instructions')}: not UTF-8 text ({err})") from None
        elif not isinstance(value, str):
            raise MotionInputError(f"{where(source, i, field='instructions')}: expected text, got "
                                   f"{type(value).__name__}")
        out.append(value)
    return tuple(out)


def load_stats(path: str | Path, key: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """q01/q99 from `{"q01": [...], "q99": [...]}` or OpenVLA's `{name: {"action": {"q01": ..., "q99": ...}}}`."""
    from motionvla_jax.atomic import read_json

    path = Path(path)
    stats = read_json(path, error=MotionInputError)
    if "q01" not in stats:
        names = sorted(k for k, v in stats.items() if isinstance(v, dict) and "action" in v)
        if key is None:
            if len(names) != 1:
                raise MotionInputError(f"{path}: {len(names)} datasets ({', '.join(names) or 'none'}); "
                                       "choose one with --stats-key")
            key = names[0]
        if key not in names:
            raise MotionInputError(f"{path}: no dataset {key!r} with 'action' statistics (found "
                                   f"{', '.join(names) or 'none'})")
        stats = stats[key]["action"]
    if not isinstance(stats, dict):
        raise MotionInputError(f"{path}: dataset {key!r}: 'action' must be a JSON object")
    out = []
    for field in ("q01", "q99"):
        if field not in stats:
            raise MotionInputError(f"{path}: missing field {field!r}")
        try:
            values = np.asarray(stats[field], dtype=np.float64)
        except (TypeError, ValueError):
            raise MotionInputError(f"{path}: field {field!r} must be {ACTION_DIMS} numbers, got "
                                   f"{str(stats[field])[:80]}") from None
        if values.shape != (ACTION_DIMS,):
            raise MotionInputError(f"{path}: field {field!r} must be {ACTION_DIMS} numbers, got shape {values.shape}")
        found_bad = first_unrepresentable(values[None])
        if found_bad is not None:
            raise MotionInputError(f"{path}: field {field!r}: {found_bad[2]} in dimension {found_bad[1]}")
        out.append(values)
    return out[0], out[1]


def label_file(episodes: EpisodeFile, fps: float, q01, q99, *, method: str = "adaptive",
               config: AdaptiveConfig | FixedConfig | None = None, batch_steps: int = 1 << 20,
               progress: bool = True) -> list[np.ndarray]:
    """Codes [T_i, 6] of every episode, labelled in padded batches of similar lengths."""
    lengths = np.diff(np.concatenate([[0], episodes.ends]))
    order = np.argsort(lengths, kind="stable")
    starts = episodes.starts
    out: list[np.ndarray | None] = [None] * len(lengths)
    meter = make_progress(len(lengths), "labelling", unit="episode", disable=not progress)
    i = 0
    while i < len(order):
        # Longest episode last in the sorted order: a batch holds episodes of similar length.
        j = i + 1
        while j < len(order) and lengths[order[j]] * (j - i + 1) <= batch_steps:
            j += 1
        chunk = order[i:j]
        width = int(lengths[chunk].max())
        batch = np.zeros((len(chunk), width, ACTION_DIMS))
        for row, e in enumerate(chunk):
            batch[row, :lengths[e]] = episodes.actions[starts[e]:starts[e] + lengths[e]]
        codes = label_batch(batch, lengths[chunk], fps, q01, q99, method=method, config=config,
                            source=episodes.source)
        for row, e in enumerate(chunk):
            out[e] = codes[row, :lengths[e]]
        meter.update(j - i)
        i = j
    meter.close()
    return out  # type: ignore[return-value]


def write_labels(path: str | Path, codes_per_episode: list[np.ndarray]) -> int:
    """One JSON line per step: {"episode": i, "step": t, "motion": "..."}; returns the number of lines."""
    from motionvla_jax.motion.text import codes_to_texts

    from motionvla_jax.atomic import atomic_path

    lines = 0
    with atomic_path(path) as tmp, open(tmp, "w") as f:  # a killed run leaves no half label file behind
        for i, codes in enumerate(codes_per_episode):
            for t, text in enumerate(codes_to_texts(codes)):
                f.write(json.dumps({"episode": i, "step": t, "motion": text}) + "\n")
            lines += len(codes)
    return lines
