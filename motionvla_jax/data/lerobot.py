"""LeRobot v3 datasets (``meta/info.json``, parquet frames, mp4 videos) as a second source beside RLDS.

Why a reader of our own: LeRobot's own package pulls torch/datasets and a video backend of its choice; the format
itself is plain parquet (read with pyarrow) and mp4 (decoded with PyAV). Layout (LeRobot ``codebase_version``
v3.x): ``meta/info.json`` (fps, features, ``data_path``/``video_path`` templates with ``chunk_index``/
``file_index``, ``splits`` like ``{"train": "0:50"}``), ``meta/episodes/chunk-*/file-*.parquet`` (one row per
episode: ``episode_index``, ``length``, ``data/chunk_index``, ``data/file_index``, and per video key
``videos/KEY/chunk_index``, ``videos/KEY/file_index``, ``videos/KEY/from_timestamp``), ``meta/tasks.parquet``
(``task_index`` -> ``task``), and data files holding many episodes' frames (``timestamp``, ``frame_index``,
``episode_index``, ``index``, ``task_index`` and the features).

A frame's image is the video frame shown at ``from_timestamp + timestamp`` of its episode, matched within
``tolerance_s`` (the frame grid is exact in the mp4's time base), so images are frame-exact against the parquet
timestamps or the episode raises a ``DataError`` naming the file, episode, step and key. An ``image`` feature
(PNG/JPEG bytes in a ``{bytes, path}`` struct column) is passed on encoded, as RLDS images are. Episodes are handed to
the declared ``DatasetSpec.standardize`` as step dicts keyed by LeRobot's feature names, so the declaration, the
statistics, the motion labels and the grain pipeline are the RLDS ones.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from motionvla_jax.data.episode import StandardEpisode
from motionvla_jax.data.errors import CorruptRecordError, DatasetNotFoundError, MissingFieldError, ShapeError
from motionvla_jax.data.spec import DatasetSpec

TOLERANCE_S = 1e-4  # LeRobot's own default tolerance between a frame time and a wanted timestamp


class LeRobotFormatError(ValueError):
    """A LeRobot dataset directory whose metadata is missing or not the v3 layout."""


def _read_table(path: Path):
    import pyarrow.parquet as pq

    try:
        return pq.read_table(path)
    except Exception as err:  # noqa: BLE001 - pyarrow raises ArrowInvalid, OSError, ... for a damaged file
        raise LeRobotFormatError(f"{path}: cannot read parquet ({type(err).__name__}: {err})") from None


def column_array(table, name: str, file: Path) -> np.ndarray:
    """A parquet column as numpy: [N] for scalars, [N, D] for fixed- or variable-length lists of equal length."""
    import pyarrow as pa

    if name not in table.column_names:
        raise LeRobotFormatError(f"{file}: no column {name!r} (has {', '.join(table.column_names)})")
    column = table.column(name).combine_chunks()
    if pa.types.is_list(column.type) or pa.types.is_fixed_size_list(column.type) \
            or pa.types.is_large_list(column.type):
        lengths = set(column.value_lengths().to_pylist()) if not pa.types.is_fixed_size_list(column.type) \
            else {column.type.list_size}
        if len(lengths) > 1:
            raise LeRobotFormatError(f"{file}: column {name!r} has rows of different lengths {sorted(lengths)}")
        width = lengths.pop() if lengths else 0
        return column.flatten().to_numpy(zero_copy_only=False).reshape(len(column), width)
    return column.to_numpy(zero_copy_only=False)


def parse_split(spec: str, total: int, file: Path) -> range:
    """``"0:50"`` -> range(0, 50), checked against the number of episodes."""
    try:
        start, stop = (int(v) for v in str(spec).split(":"))
    except ValueError:
        raise LeRobotFormatError(f"{file}: split range {spec!r} is not 'START:STOP'") from None
    if not 0 <= start <= stop <= total:
        raise LeRobotFormatError(f"{file}: split range {spec!r} lies outside the {total} episodes")
    return range(start, stop)


class LeRobotSource(Sequence):
    """``StandardEpisode`` per episode of a declared LeRobot v3 dataset (its ``DatasetSpec``) at ``DATA_DIR/NAME``
    (picklable)."""

    def __init__(self, spec: DatasetSpec, data_dir: str | os.PathLike, split: str = "train", *,
                 version: str | None = None, tolerance_s: float = TOLERANCE_S, wrist: bool = False):
        del version  # LeRobot datasets are not versioned on disk; accepted so callers treat both sources alike
        self.spec = spec
        name = spec.name
        if self.spec.source_format != "lerobot":
            raise LeRobotFormatError(f"dataset {name!r} is not declared with \"format\": \"lerobot\"")
        self.path = Path(data_dir) / name
        self.split = split
        self.tolerance_s = float(tolerance_s)
        self.wrist = bool(wrist)
        if self.wrist:
            self.spec.require_key("wrist_image_key")
        info_file = self.path / "meta" / "info.json"
        if not info_file.is_file():
            raise DatasetNotFoundError(f"{info_file}: missing (expected a LeRobot v3 dataset at {self.path})")
        from motionvla_jax import atomic

        self.info = atomic.read_json(info_file, error=LeRobotFormatError)
        version_text = str(self.info.get("codebase_version", ""))
        if not version_text.startswith("v3"):
            raise LeRobotFormatError(f"{info_file}: codebase_version {version_text!r}; only the v3 layout is read "
                                     "(convert older datasets with LeRobot's v2.1 -> v3.0 converter)")
        for key in ("fps", "features", "data_path"):
            if key not in self.info:
                raise LeRobotFormatError(f"{info_file}: no {key!r}")
        if abs(float(self.info["fps"]) - self.spec.fps) > 1e-6:
            raise LeRobotFormatError(f"{info_file}: fps {self.info['fps']} but the declaration "
                                     f"{self.spec.declaration} says {self.spec.fps}")
        self.spec.check_features(self.spec, self.info["features"], info_file)
        self._episodes = self._read_episodes()
        self._tasks = self._read_tasks()
        total = len(self._episodes["episode_index"])
        splits = self.info.get("splits") or {"train": f"0:{total}"}
        if split == "all":
            chosen = range(total)
        elif split in splits:
            chosen = parse_split(splits[split], total, info_file)
        else:
            raise DatasetNotFoundError(f"{info_file}: no split {split!r}; available: {sorted(splits)} or 'all'")
        self.rows = list(chosen)  # positions in the episodes table, in episode order

    def _read_episodes(self) -> dict[str, np.ndarray]:
        files = sorted((self.path / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise LeRobotFormatError(f"{self.path / 'meta' / 'episodes'}: no chunk-*/file-*.parquet episode tables")
        import pyarrow as pa

        table = pa.concat_tables([_read_table(f) for f in files], promote_options="default")
        needed = ["episode_index", "length", "data/chunk_index", "data/file_index"]
        for key in self._camera_keys():
            if key in self.info["features"] and self.info["features"][key].get("dtype") == "video":
                needed += [f"videos/{key}/{k}" for k in ("chunk_index", "file_index", "from_timestamp")]
        out = {name: column_array(table, name, files[0].parent.parent) for name in needed}
        order = np.argsort(out["episode_index"], kind="stable")
        return {k: v[order] for k, v in out.items()}

    def _camera_keys(self) -> tuple[str, ...]:
        """The image features read: the primary camera, and the wrist camera when opened with ``wrist=True``."""
        return (self.spec.image_key,) + ((self.spec.wrist_image_key,) if self.wrist else ())

    def _read_tasks(self) -> dict[int, str]:
        file = self.path / "meta" / "tasks.parquet"
        if self.spec.instruction_key != "task":
            return {}
        if not file.is_file():
            raise LeRobotFormatError(f"{file}: missing (the task texts)")
        table = _read_table(file)
        index = column_array(table, "task_index", file)
        # LeRobot writes the task text as the pandas index named "task", which pyarrow reads back as a column.
        texts = column_array(table, "task", file)
        return {int(i): str(t) for i, t in zip(index, texts)}

    def __len__(self) -> int:
        return len(self.rows)

    def _template(self, key: str, **fields) -> Path:
        path = (self.path / self.info[key].format(**fields)).resolve()
        root = self.path.resolve()
        if os.path.commonpath([root, path]) != str(root):
            raise LeRobotFormatError(f"{self.path / 'meta' / 'info.json'}: {key} points outside the dataset: {path}")
        return path

    def raw_episode(self, index: int) -> dict[str, Any]:
        """Steps of episode ``index`` (position in the split) as dicts keyed by LeRobot feature names; the image
        is the decoded frame (uint8 [H, W, 3]) and ``task`` the task text."""
        if not -len(self) <= index < len(self):
            raise IndexError(f"{self.spec.name}: episode {index} out of range ({len(self)} episodes)")
        row = self.rows[index % len(self)]
        ep = {k: v[row] for k, v in self._episodes.items()}
        episode_index = int(ep["episode_index"])
        where = dict(dataset=self.spec.name, episode=episode_index)
        data_file = self._template("data_path", chunk_index=int(ep["data/chunk_index"]),
                                   file_index=int(ep["data/file_index"]))
        import pyarrow.compute as pc
        import pyarrow.parquet as pq

        try:
            table = pq.read_table(data_file, filters=pc.field("episode_index") == episode_index)
        except Exception as err:  # noqa: BLE001
            raise CorruptRecordError(f"cannot read parquet ({type(err).__name__}: {err})", field="data",
                                     file=str(data_file), **where) from None
        frame_index = column_array(table, "frame_index", data_file)
        order = np.argsort(frame_index, kind="stable")
        if len(order) != int(ep["length"]) or not np.array_equal(frame_index[order], np.arange(len(order))):
            raise ShapeError(f"{len(order)} frames with frame_index not 0..{int(ep['length']) - 1} (episode table "
                             "says length {})".format(int(ep["length"])), field="frame_index",
                             file=str(data_file), **where)
        keys = {self.spec.standardize_fn.action.key}
        if self.spec.standardize_fn.state is not None:
            keys.add(self.spec.standardize_fn.state.key)
        if self.spec.proprio_key is not None:
            keys.add(self.spec.proprio_key)
        columns = {k: column_array(table, k, data_file)[order] for k in keys}
        timestamps = column_array(table, "timestamp", data_file)[order].astype(np.float64).reshape(-1)
        steps = [{k: v[t] for k, v in columns.items()} for t in range(len(order))]
        if self.spec.instruction_key == "task":
            task_index = column_array(table, "task_index", data_file)[order]
            for t, task in enumerate(task_index):
                if int(task) not in self._tasks:
                    raise MissingFieldError(f"task_index {int(task)} is not in meta/tasks.parquet", step=t,
                                            field="task_index", file=str(data_file), **where)
                steps[t]["task"] = self._tasks[int(task)]
        for key in self._camera_keys():
            if self.info["features"][key].get("dtype") == "image":
                frames = image_bytes(table, key, data_file, where)[order]  # encoded PNG/JPEG per frame
            else:
                frames = self._frames(ep, timestamps, where, key)
            for t, frame in enumerate(frames):
                steps[t][key] = frame
        return {"steps": steps}

    def _frames(self, ep: dict, timestamps: np.ndarray, where: dict, key: str) -> np.ndarray:
        file = self._template("video_path", video_key=key, chunk_index=int(ep[f"videos/{key}/chunk_index"]),
                              file_index=int(ep[f"videos/{key}/file_index"]))
        wanted = float(ep[f"videos/{key}/from_timestamp"]) + timestamps
        return decode_frames(file, wanted, self.tolerance_s, field=key, **where)

    def __getitem__(self, index: int) -> StandardEpisode:
        episode = self.rows[index % len(self)] if -len(self) <= index < len(self) else index
        raw = self.raw_episode(index)
        return self.spec.standardize(raw, episode=int(self._episodes["episode_index"][episode]), wrist=self.wrist)


def image_bytes(table, key: str, file: Path, where: dict) -> np.ndarray:
    """Encoded images of an ``image`` feature, stored by LeRobot as a struct column ``{bytes, path}`` per frame."""
    import pyarrow as pa

    if key not in table.column_names:
        raise LeRobotFormatError(f"{file}: no column {key!r} (has {', '.join(table.column_names)})")
    column = table.column(key).combine_chunks()
    if not pa.types.is_struct(column.type) or column.type.get_field_index("bytes") < 0:
        raise ShapeError(f"expected an image struct {{bytes, path}}, got {column.type}", field=key, file=str(file),
                         **where)
    values = column.field("bytes").to_pylist()
    for t, value in enumerate(values):
        if not isinstance(value, bytes) or not value:
            raise MissingFieldError("image has no bytes (only a path?)", step=t, field=key, file=str(file), **where)
    out = np.empty(len(values), dtype=object)
    out[:] = values
    return out


def decode_frames(file: Path, wanted: np.ndarray, tolerance_s: float, *, dataset: str, episode: int,
                  field: str) -> np.ndarray:
    """uint8 [len(wanted), H, W, 3]: for each wanted time (s), the decoded frame whose presentation time is within
    ``tolerance_s`` of it. Seeks to the key frame before the first wanted time and decodes forward."""
    import av

    where = dict(dataset=dataset, episode=episode, field=field, file=str(file))
    if not file.is_file():
        raise MissingFieldError("video file is missing", **where)
    out: list[np.ndarray | None] = [None] * len(wanted)
    first, last = float(wanted.min()), float(wanted.max())
    try:
        with av.open(str(file)) as container:
            stream = container.streams.video[0]
            if first > 0:
                container.seek(int(first / stream.time_base), stream=stream, backward=True, any_frame=False)
            for frame in container.decode(stream):
                if frame.pts is None:
                    continue
                t = float(frame.pts * stream.time_base)
                if t > last + tolerance_s:
                    break
                hits = np.flatnonzero(np.abs(wanted - t) <= tolerance_s)
                if hits.size:
                    image = frame.to_ndarray(format="rgb24")
                    for h in hits:
                        out[h] = image
    except av.FFmpegError as err:
        raise CorruptRecordError(f"cannot decode video: {err}", **where) from None
    for step, image in enumerate(out):
        if image is None:
            raise MissingFieldError(f"no video frame within {tolerance_s}s of timestamp {wanted[step]:.6f}s",
                                    step=step, **where)
    return np.stack(out)

