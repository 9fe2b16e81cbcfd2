"""Episode files for the command line: `.npz` with `actions [N, 7]` and cumulative `episode_ends`, statistics
JSON files, and labelling many episodes in padded batches with progress."""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from motionvla_jax.motion.config import AdaptiveConfig, FixedConfig
from motionvla_jax.motion.errors import MotionInputError, where
from motionvla_jax.motion.labeler import ACTION_DIMS, check_finite, check_fps, label_batch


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
    """
    path = Path(path)
    source = str(path)
    if not path.is_file():
        raise FileNotFoundError(f"{source}: no such file")
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as err:
        raise MotionInputError(f"{source}: not a readable .npz file ({err})") from None
    with data:
        if "actions" not in data:
            raise MotionInputError(f"{source}: missing field 'actions' (found {sorted(data.files)})")
        actions = data["actions"]
        if actions.ndim != 2 or actions.shape[1] != ACTION_DIMS or not np.issubdtype(actions.dtype, np.number):
            raise MotionInputError(f"{where(source, field='actions')}: expected a numeric [N, 7] array, got shape "
                                   f"{actions.shape} dtype {actions.dtype}")
        if len(actions) == 0:
            raise MotionInputError(f"{where(source, 0, field='actions')}: the episode is empty")
        ends = check_episode_ends(data["episode_ends"], len(actions), source) if "episode_ends" in data else \
            np.array([len(actions)], dtype=np.int64)
        fps = check_fps(data["fps"], source) if "fps" in data else None
        instructions = tuple(str(s) for s in data["instructions"]) if "instructions" in data else None
        fields = {name: data[name] for name in ("eef_pos", "eef_euler") if name in data}
        found = sorted(data.files)
        if instructions is not None and len(instructions) != len(ends):
            raise MotionInputError(f"{where(source, field='instructions')}: {len(instructions)} instructions for "
                                   f"{len(ends)} episodes")
    actions = actions.astype(np.float64)
    # Errors name the episode and the step inside it, not the row of the concatenated array.
    rows = np.argwhere(~np.isfinite(actions))
    if rows.size:
        row = int(rows[0][0])
        i = int(np.searchsorted(ends, row, side="right"))
        start = 0 if i == 0 else int(ends[i - 1])
        check_finite(actions[None, start:ends[i]], np.array([ends[i] - start]), source, first_episode=i)
    if signal == "states":
        actions = _state_signal(fields, actions, ends, source, found)
    elif signal != "actions":
        raise MotionInputError(f"{source}: signal must be one of {SIGNALS}, got {signal!r}")
    return EpisodeFile(source, actions, ends, fps, instructions)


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
        if arr.shape != (len(actions), 3) or not np.issubdtype(arr.dtype, np.number):
            raise MotionInputError(f"{where(source, field=name)}: expected a numeric [{len(actions)}, 3] array like "
                                   f"'actions', got shape {arr.shape} dtype {arr.dtype}")
        arrays[name] = arr.astype(np.float64)
    out = np.empty_like(actions)
    starts = np.concatenate([[0], ends[:-1]])
    for i, (s, e) in enumerate(zip(starts, ends)):
        euler = arrays["eef_euler"][s:e] if "eef_euler" in arrays else None
        out[s:e] = state_signal(arrays["eef_pos"][s:e], actions[s:e], euler, source=source, episode=i)
    return out


def load_stats(path: str | Path, key: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """q01/q99 from `{"q01": [...], "q99": [...]}` or OpenVLA's `{name: {"action": {"q01": ..., "q99": ...}}}`."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        stats = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise MotionInputError(f"{path}: not a JSON file ({err})") from None
    if not isinstance(stats, dict):
        raise MotionInputError(f"{path}: expected a JSON object, got {type(stats).__name__}")
    if "q01" not in stats:
        names = sorted(k for k, v in stats.items() if isinstance(v, dict) and "action" in v)
        if key is None:
            if len(names) != 1:
                raise MotionInputError(f"{path}: {len(names)} datasets ({', '.join(names) or 'none'}); "
                                       "choose one with --stats-key")
            key = names[0]
        if key not in names:
            raise KeyError(f"{path}: no dataset {key!r} with 'action' statistics (found {', '.join(names)})")
        stats = stats[key]["action"]
    for field in ("q01", "q99"):
        if field not in stats:
            raise MotionInputError(f"{path}: missing field {field!r}")
    return np.asarray(stats["q01"], dtype=np.float64), np.asarray(stats["q99"], dtype=np.float64)


class Progress:
    """Prints `what i/n (ETA s)` to stderr at most once a second, and once at the end."""

    def __init__(self, total: int, what: str, stream=None) -> None:
        self.total, self.what, self.stream = total, what, stream or sys.stderr
        self.start = self.last = time.perf_counter()

    def update(self, done: int) -> None:
        now = time.perf_counter()
        if now - self.last < 1.0 and done < self.total:
            return
        self.last = now
        eta = (now - self.start) / max(done, 1) * (self.total - done)
        print(f"{self.what} {done}/{self.total} ({now - self.start:.1f}s, ETA {eta:.1f}s)", file=self.stream)


def label_file(episodes: EpisodeFile, fps: float, q01, q99, *, method: str = "adaptive",
               config: AdaptiveConfig | FixedConfig | None = None, batch_steps: int = 1 << 20,
               progress: bool = True) -> list[np.ndarray]:
    """Codes [T_i, 6] of every episode, labelled in padded batches of similar lengths."""
    lengths = np.diff(np.concatenate([[0], episodes.ends]))
    order = np.argsort(lengths, kind="stable")
    starts = episodes.starts
    out: list[np.ndarray | None] = [None] * len(lengths)
    meter = Progress(len(lengths), "labelled episodes") if progress else None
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
        i = j
        if meter:
            meter.update(i)
    return out  # type: ignore[return-value]


def write_labels(path: str | Path, codes_per_episode: list[np.ndarray]) -> int:
    """One JSON line per step: {"episode": i, "step": t, "motion": "..."}; returns the number of lines."""
    from motionvla_jax.motion.text import codes_to_texts

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = 0
    with path.open("w") as f:
        for i, codes in enumerate(codes_per_episode):
            for t, text in enumerate(codes_to_texts(codes)):
                f.write(json.dumps({"episode": i, "step": t, "motion": text}) + "\n")
            lines += len(codes)
    return lines
