"""Per-dataset action statistics in OpenVLA's ``dataset_statistics.json`` shape, cached by dataset and transform.

One pass over the episodes: each is standardized (images stay encoded, never decoded) and only its actions and
states are kept. ``q01``/``q99`` are ``np.quantile`` over all transitions (REFERENCE_ALGORITHMS.md §2.3).
``proprio`` summarizes the standardized end-effector states (OpenVLA's shape); ``state``, where the dataset names a
``proprio_key``, the raw proprio vector the model's optional state token sees (normalized with its q01/q99).
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from motionvla_jax import atomic
from motionvla_jax.data import cache, registry
from motionvla_jax.data.errors import DataError
from motionvla_jax.data.spec import ACTION_DIMENSIONS, DatasetSpec
from motionvla_jax.motion.magnitude import MAX_ABS_VALUE

# EEF_POS: six normalized dims, the gripper (absolute 0/1) is not normalized.
ACTION_NORMALIZATION_MASK = (True, True, True, True, True, True, False)
CACHE_VERSION = "motionvla-stats-2"  # 2: the "state" entry of the raw proprio vector


def summarize(values: np.ndarray) -> dict[str, list[float]]:
    """mean, std, min, max, q01, q99 over axis 0 of [N, D] values."""
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 2 or values.shape[0] == 0:
        raise ValueError(f"need [N, D] values with N > 0, got shape {values.shape}")
    return {"mean": values.mean(0).tolist(), "std": values.std(0).tolist(), "max": values.max(0).tolist(),
            "min": values.min(0).tolist(), "q01": np.quantile(values, 0.01, axis=0).tolist(),
            "q99": np.quantile(values, 0.99, axis=0).tolist()}


def compute_statistics(episodes: Iterable[tuple[np.ndarray, ...]],
                       mask: tuple[bool, ...] = ACTION_NORMALIZATION_MASK) -> dict:
    """Statistics from (actions [T, 7], states [T, 7] | None[, proprio [T, S] | None]) per episode, one entry in
    the OpenVLA shape; with proprio vectors also a ``state`` entry (mean std min max q01 q99 over them)."""
    actions, states, proprio_rows = [], [], []
    for episode in episodes:
        episode_actions, episode_states = episode[0], episode[1]
        actions.append(np.asarray(episode_actions, np.float32))
        if episode_states is not None:
            states.append(np.asarray(episode_states, np.float32))
        if len(episode) > 2 and episode[2] is not None:
            proprio_rows.append(np.asarray(episode[2], np.float32))
    if not actions:
        raise ValueError("no episodes to compute statistics from")
    all_actions = np.concatenate(actions)
    if len(mask) != all_actions.shape[1]:
        raise ValueError(f"mask has {len(mask)} entries for {all_actions.shape[1]} action dims")
    # Datasets without an EEF state get zero proprio statistics, as OpenVLA stores them.
    proprio = np.concatenate(states) if states else np.zeros((1, all_actions.shape[1]), np.float32)
    entry = {"action": {**summarize(all_actions), "mask": list(mask)}, "proprio": summarize(proprio),
             "num_transitions": int(all_actions.shape[0]), "num_trajectories": len(actions)}
    if proprio_rows:
        widths = sorted({rows.shape[1] for rows in proprio_rows})
        if len(widths) != 1:
            raise ValueError(f"proprio vectors of different lengths {widths} across episodes")
        entry["state"] = summarize(np.concatenate(proprio_rows))
    return entry


def statistics_key(dataset_path: Path, spec: registry.DatasetSpec, split: str) -> str:
    """sha256 of the dataset's info + features, its shard files' names, sizes and modification times (RLDS), the
    split and the standardization's source."""
    files = ("dataset_info.json", "features.json") if spec.source_format == "rlds" else ("meta/info.json",)
    shards = shard_signature(dataset_path) if spec.source_format == "rlds" else ""
    return cache.key(CACHE_VERSION, split, *((dataset_path / f).read_text() for f in files), shards,
                     spec.source_fingerprint())


def shard_signature(dataset_path: Path) -> str:
    """``name size mtime`` of every data file of a tfds directory (not its metadata, caches or temp files): a shard
    rewritten in place under unchanged metadata gets new statistics and a new index, never the cached ones."""
    skip = ("dataset_info.json", "features.json")
    lines = []
    for entry in sorted(os.scandir(dataset_path), key=lambda e: e.name):
        if (entry.is_file() and entry.name not in skip and not entry.name.startswith((".", "dataset_statistics_",
                                                                                       "motionvla_index_"))
                and ".tmp" not in entry.name):
            info = entry.stat()
            lines.append(f"{entry.name} {info.st_size} {info.st_mtime_ns}")
    return "\n".join(lines)


def cache_path(dataset_path: Path, key: str, cache_dir: str | os.PathLike | None = None) -> Path:
    """``DATASET_DIR/dataset_statistics_<key>.json``, or under a user cache dir when the dataset is read-only."""
    return cache.location(dataset_path, f"dataset_statistics_{key}.json", cache_dir)


def dataset_statistics(dataset: str | DatasetSpec, data_dir: str | os.PathLike, *, split: str = "all",
                       version: str | None = None,
                       cache_dir: str | os.PathLike | None = None, use_cache: bool = True,
                       skip_bad_episodes: bool = False, progress_every_s: float = 2.0, stream=None) -> dict:
    """Statistics of a dataset (its spec, or a name looked up here), one OpenVLA-shaped entry, computed once and
    cached.

    ``skip_bad_episodes=True`` leaves out episodes that raise a ``DataError`` and reports their count as
    ``num_skipped_episodes``; by default the first bad episode raises.
    """
    from motionvla_jax.progress import progress as make_progress
    from motionvla_jax.data.sources import open_dataset

    stream = stream if stream is not None else sys.stderr
    source = open_dataset(dataset, data_dir, split, version=version)
    name = source.spec.name
    path = source.raw.path if hasattr(source, "raw") else source.path  # RLDS: .../NAME/VERSION; LeRobot: its root
    target = cache_path(path, statistics_key(path, source.spec, split), cache_dir)
    if use_cache and target.is_file():
        cached = _read_cache(target, stream)
        # A cache written by a skipping run must not hide bad episodes from a strict one: recompute (and raise).
        if cached is not None and (skip_bad_episodes or not cached.get("num_skipped_episodes")):
            print(f"stats {name}: cached {target}", file=stream)
            warn_narrow_dimensions(name, cached, stream, unused=source.spec.unused_action_dims, key=target)
            return cached
    # Each process of a multi-host job reads its own episodes; data.stats_sharded merges them exactly.
    from motionvla_jax.data import stats_sharded

    process, processes = stats_sharded.process_shard()
    mine = stats_sharded.shard_indices(len(source), process, processes)
    skipped = 0

    def episodes(pass_number: int):
        nonlocal skipped
        label = f"stats {name}" + (f" (pass {pass_number})" if pass_number > 1 else "")
        with make_progress(len(mine), label, every_s=progress_every_s, stream=stream, unit="episode") as bar:
            for i in mine:
                try:
                    episode = source[i]
                except DataError as err:
                    if not skip_bad_episodes:
                        raise
                    if pass_number == 1:
                        skipped += 1
                        print(f"stats {name}: skipping: {err}", file=stream)
                    continue
                finally:
                    bar.update()
                yield {"action": episode.actions, "proprio": episode.states, "state": episode.proprio}

    entry = stats_sharded.statistics_entry(episodes, ACTION_NORMALIZATION_MASK)
    entry["num_skipped_episodes"] = stats_sharded.total(skipped)
    warn_narrow_dimensions(name, entry, stream, unused=source.spec.unused_action_dims, key=target)
    try:
        if process == 0:  # one writer for the job
            atomic.write_text(target, json.dumps(entry, indent=2))  # a concurrent reader never sees half a file
    except OSError as err:  # the cache only saves time: an unwritable one is said, not fatal
        print(f"stats {name}: cache not written ({err})", file=stream)
    return entry


def narrow_dimensions(entry: dict, *, unused: tuple[int, ...] = (), atol: float = 1e-6,
                      rtol: float = 1e-3) -> list[str]:
    """Normalized action dimensions whose q01 ~= q99: ``2 (a - q01) / (q99 - q01) - 1`` blows tiny noise up to
    full-scale values there (a known cause of diverging losses). All of them in one line naming each.

    ``unused`` dimensions (the spec's ``unused_action_dims``: no rotation on an xyz-only arm) are expected to be
    constant and left out; one that varies after all gets a line of its own (the declaration is then wrong)."""
    action = entry["action"]
    narrow, varying = [], []
    for d, (lo, hi, low, high, used) in enumerate(zip(action["q01"], action["q99"], action["min"], action["max"],
                                                      action["mask"])):
        label = f"{d} ({ACTION_DIMENSIONS[d] if d < len(ACTION_DIMENSIONS) else d})"
        if d in unused:
            if low != high:
                varying.append(f"{label} ({low:.6g} .. {high:.6g})")
        elif used and abs(hi - lo) <= atol + rtol * max(abs(lo), abs(hi)):
            narrow.append((label, f"{lo:.6g} .. {hi:.6g}"))
    out = []
    if len(narrow) == 1:
        out.append(f"action dimension {narrow[0][0]} has q01 ~= q99 ({narrow[0][1]}): normalizing by this range "
                   "magnifies noise; check the declaration (a constant or missing dimension? one the robot never "
                   "commands goes in unused_action_dims)")
    elif narrow:
        out.append(f"action dimensions {', '.join(n for n, _ in narrow)} have q01 ~= q99 "
                   f"({'; '.join(r for _, r in narrow)}): normalizing by these ranges magnifies noise; check the "
                   "declaration (constant or missing dimensions? ones the robot never commands go in "
                   "unused_action_dims)")
    if varying:
        many = len(varying) > 1
        out.append(f"action dimension{'s' if many else ''} {', '.join(varying)} {'are' if many else 'is'} declared "
                   f"unused but {'vary' if many else 'varies'} (min .. max): normalized like the others; check "
                   "unused_action_dims and action.rotation")
    return out


def narrow_state_dimensions(state: dict, *, atol: float = 1e-6, rtol: float = 1e-3) -> list[str]:
    """The same check for the ``state`` entry (the proprio vector the model's state token sees), minus the dims that
    never vary (min == max: normalized to 0, harmless)."""
    out = []
    for d, (lo, hi, low, high) in enumerate(zip(state["q01"], state["q99"], state["min"], state["max"])):
        if low != high and abs(hi - lo) <= atol + rtol * max(abs(lo), abs(hi)):
            out.append(f"state dimension {d} has q01 ~= q99 ({lo:.6g} .. {hi:.6g}) but varies ({low:.6g} .. "
                       f"{high:.6g}): normalizing the proprio input by this range magnifies noise")
    return out


_WARNED: set[tuple[str, str]] = set()  # (statistics file, line) already printed by this process


def warn_narrow_dimensions(name: str, entry: dict, stream, *, unused: tuple[int, ...] = (),
                           key: str | os.PathLike | None = None) -> list[str]:
    """Prints the narrow-dimension lines of ``entry`` as ``stats NAME: warning: ...``, each once per process for
    the same statistics ``key`` (several runs of one process, e.g. the experiment's arms, share the data); returns
    the lines."""
    lines = narrow_dimensions(entry, unused=unused)
    for line in lines:
        if key is None or (os.fspath(key), line) not in _WARNED:
            print(f"stats {name}: warning: {line}", file=stream)
        if key is not None:
            _WARNED.add((os.fspath(key), line))
    return lines


def _read_cache(path: Path, stream) -> dict | None:
    """A cached entry, or None (and a note) when the cache file is damaged: it is then rebuilt, never trusted."""
    try:
        entry = json.loads(path.read_text())
        _check_entry(entry, path, "cache")
    except (OSError, UnicodeDecodeError, ValueError) as err:
        print(f"stats: ignoring damaged cache {path} ({err}); recomputing", file=stream)
        return None
    return entry


def _check_entry(entry, path: Path, name: str) -> None:
    """One dataset's statistics, everything the pipeline and the policy normalize with: ``action`` with
    q01/q99/min/max/mask, one value per action dimension, and (where present) ``state`` with q01/q99/min/max of
    equal length; numbers finite, ``q01 <= q99`` and ``min <= max`` in every dimension, ``std >= 0``. A problem is
    one ``ValueError`` naming the file, the dataset and the field (``action.q01``)."""
    if not isinstance(entry, dict) or not isinstance(entry.get("action"), dict):
        raise ValueError(f"{path}: dataset {name!r}: expected an object with 'action' statistics")
    _check_part(entry["action"], "action", path, name, width=len(ACTION_NORMALIZATION_MASK))
    if "state" in entry:
        if not isinstance(entry["state"], dict):
            raise ValueError(f"{path}: dataset {name!r} field 'state' must be an object with q01/q99/min/max, got "
                             f"{json.dumps(entry['state'])[:80]}")
        _check_part(entry["state"], "state", path, name, width=None)


def _check_part(part: dict, label: str, path: Path, name: str, *, width: int | None) -> None:
    """The checks of ``_check_entry`` on one of its entries (``action`` with its mask, or ``state``)."""
    where = f"{path}: dataset {name!r} field"
    required = ("q01", "q99", "min", "max", "mask") if label == "action" else ("q01", "q99", "min", "max")
    arrays = {}
    for key in required + tuple(k for k in ("mean", "std") if k in part):
        if key not in part:
            raise ValueError(f"{path}: dataset {name!r} {label} statistics lack {key!r}")
        value = part[key]
        if not isinstance(value, list) or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                  or (key == "mask" and isinstance(v, bool)) for v in value):
            raise ValueError(f"{where} '{label}.{key}' must be a list of numbers, got {json.dumps(value)[:80]}")
        if key != "mask" and not np.all(np.abs(np.asarray(value, np.float64)) <= MAX_ABS_VALUE):
            raise ValueError(f"{where} '{label}.{key}' holds a non-finite or too large value")
        arrays[key] = np.asarray(value, np.float64)
    lengths = {key: len(value) for key, value in arrays.items()}
    if len(set(lengths.values())) != 1:
        raise ValueError(f"{where} '{label}': q01/q99/min/max{'/mask' if label == 'action' else ''} must have one "
                         f"value per dimension each, got lengths {lengths}")
    if width is not None and lengths["q01"] != width:
        raise ValueError(f"{where} '{label}': {lengths['q01']} dimensions, the actions have {width} "
                         f"({', '.join(ACTION_DIMENSIONS)})")
    for low, high in (("q01", "q99"), ("min", "max")):
        wrong = np.flatnonzero(arrays[low] > arrays[high])
        if wrong.size:
            d = int(wrong[0])
            raise ValueError(f"{where} '{label}.{low}': dimension {d}: {low} {arrays[low][d]:.6g} > {high} "
                             f"{arrays[high][d]:.6g} (the bounds are swapped or damaged)")
    if "std" in arrays and np.any(arrays["std"] < 0):
        d = int(np.flatnonzero(arrays["std"] < 0)[0])
        raise ValueError(f"{where} '{label}.std': dimension {d}: negative standard deviation {arrays['std'][d]:.6g}")


def save_dataset_statistics(statistics: dict[str, dict], path: str | os.PathLike) -> Path:
    """Write ``{dataset_name: entry}`` as ``dataset_statistics.json`` (a directory gets that file name)."""
    text = os.fspath(path)
    path = Path(path)
    if path.is_dir() or text.endswith((os.sep, "/")):  # "out/" names a directory even before it exists
        path = path / "dataset_statistics.json"
    return atomic.write_text(path, json.dumps(statistics, indent=2))


def load_dataset_statistics(path: str | os.PathLike) -> dict[str, dict]:
    """``{dataset: entry}`` from a ``dataset_statistics.json`` (or a directory holding one), every entry checked;
    a problem is one ``ValueError`` naming the file, the dataset and the field."""
    path = Path(path)
    if path.is_dir():
        path = path / "dataset_statistics.json"
    statistics = atomic.read_json(path)
    for name, entry in statistics.items():
        _check_entry(entry, path, name)
    return statistics
