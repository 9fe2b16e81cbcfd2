"""Random access to the raw episodes of an RLDS dataset on disk, in array_record or TFRecord, without TensorFlow.

``EpisodeSource`` is a picklable sequence of raw episodes (nested dicts of numpy values, images left encoded as
bytes, text as bytes). array_record is read through tfds' data source; TFRecord shards get a byte-offset index built
from their record framing (length, masked crc32c, data, masked crc32c), and each record is deserialized with the
dataset's own ``features.json``. ``StandardSource`` adds the registry's standardization on top.
"""

from __future__ import annotations

import json
import os
import re
import struct
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from motionvla_jax.data import registry, rlds_layout
from motionvla_jax.data.episode import StandardEpisode
from motionvla_jax.data.lerobot import LeRobotSource
from motionvla_jax.data.rlds_layout import VERSION_PATTERN, check_version, rlds_feature  # noqa: F401  (re-exported)
from motionvla_jax.data.spec import DatasetSpec
from motionvla_jax.data.errors import CorruptRecordError, DataError, DatasetNotFoundError


def dataset_dir(dataset: str | DatasetSpec, data_dir: str | os.PathLike, version: str | None = None) -> Path:
    """``DATA_DIR/NAME/VERSION`` of a dataset (a spec, or a name looked up here), a prepared tfds dataset."""
    return rlds_layout.dataset_dir(resolve(dataset, data_dir), data_dir, version)


def resolve(dataset: str | DatasetSpec, data_dir: str | os.PathLike | None) -> DatasetSpec:
    """A spec as given, or the registry's for a name: the readers' entry points take either, so a caller that
    already holds the spec (the pipeline's ``ResolvedDataset``) never has it looked up again."""
    return dataset if isinstance(dataset, DatasetSpec) else registry.get(dataset, data_dir)


def _image_skip_decoders(features) -> dict:
    """A tfds decoders tree that leaves every Image feature encoded (bytes): decoding is the caller's choice."""
    import tensorflow_datasets as tfds

    def walk(feature):
        if isinstance(feature, tfds.features.Image):
            return tfds.decode.SkipDecoding()
        if isinstance(feature, tfds.features.Dataset):
            return walk(feature.feature)
        if isinstance(feature, tfds.features.FeaturesDict):
            tree = {key: walk(sub) for key, sub in feature.items()}
            return {key: sub for key, sub in tree.items() if sub is not None} or None
        return None

    return walk(features) or {}


class TFRecordShards:
    """Random access to the records of TFRecord files through a byte-offset index (built by one header scan)."""

    def __init__(self, paths: Sequence[str | os.PathLike], *, verify_crc: bool = True, dataset: str = "?"):
        self.paths = [str(p) for p in paths]
        self.verify_crc = verify_crc
        self.dataset = dataset
        self.index: list[tuple[int, int, int]] = []  # (file number, data offset, data length)
        for number, path in enumerate(self.paths):
            self.index.extend((number, offset, length) for offset, length in scan_tfrecord(path))
        self._fds: dict[int, int] = {}
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self.index)

    def file_counts(self) -> list[int]:
        """Records per file, in ``paths`` order."""
        counts = [0] * len(self.paths)
        for number, _, _ in self.index:
            counts[number] += 1
        return counts

    def _fd(self, number: int) -> int:
        with self._lock:  # open each file once, even when reader threads race for it
            if number not in self._fds:
                self._fds[number] = os.open(self.paths[number], os.O_RDONLY)
            return self._fds[number]

    def __getitem__(self, i: int) -> bytes:
        number, offset, length = self.index[i]
        # pread carries its own offset: reader threads share the descriptor without a seek/read race.
        data = os.pread(self._fd(number), length + 4, offset)
        if len(data) != length + 4:
            raise CorruptRecordError(f"record {i} is truncated (file ends inside it)", dataset=self.dataset,
                                     episode=i, field="record", file=self.paths[number])
        # Always verified by default: one flipped bit can turn an action into -7e35 that parses fine.
        if self.verify_crc and struct.unpack("<I", data[length:])[0] != masked_crc32c(data[:length]):
            raise CorruptRecordError(f"record {i} (byte {offset}) fails its crc32c check: the file is damaged",
                                     dataset=self.dataset, episode=i, field="record", file=self.paths[number])
        return data[:length]

    def __getstate__(self):
        return {"paths": self.paths, "verify_crc": self.verify_crc, "index": self.index, "dataset": self.dataset}

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._fds = {}
        self._lock = threading.Lock()

    def __del__(self, _close=os.close):  # bound here: collected at interpreter exit, ``os`` may be gone
        for fd in getattr(self, "_fds", {}).values():
            try:
                _close(fd)
            except OSError:
                pass


def scan_tfrecord(path: str | os.PathLike) -> list[tuple[int, int]]:
    """(data offset, data length) of every record in one TFRecord file, reading only the 12-byte headers."""
    out = []
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        pos = 0
        while pos < size:
            header = f.read(12)
            if len(header) != 12:
                raise ValueError(f"{path}: truncated record header at byte {pos}")
            length, length_crc = struct.unpack("<QI", header)
            if length_crc != masked_crc32c(header[:8]):
                raise ValueError(f"{path}: bad length crc at byte {pos}; not a TFRecord file?")
            out.append((pos + 12, length))
            pos += 12 + length + 4
            f.seek(pos)
    return out


def masked_crc32c(data: bytes) -> int:
    """TFRecord's masked crc32c: rotate right by 15 and add a constant."""
    import google_crc32c

    crc = google_crc32c.value(data)
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def tfrecord_frame(data: bytes) -> bytes:
    """One record in TFRecord framing."""
    header = struct.pack("<Q", len(data))
    return header + struct.pack("<I", masked_crc32c(header)) + data + struct.pack("<I", masked_crc32c(data))


class DatasetMetadataError(ValueError):
    """A prepared dataset directory whose ``dataset_info.json`` or ``features.json`` cannot be read."""


def open_builder(path: Path):
    """``tfds.builder_from_directory``, with a damaged ``dataset_info.json``/``features.json`` named in one
    ``DatasetMetadataError`` instead of tfds' own exception types."""
    import tensorflow_datasets as tfds

    from motionvla_jax import atomic

    for name in ("dataset_info.json", "features.json"):
        file = Path(path) / name
        if not file.is_file():
            raise DatasetNotFoundError(f"{file}: missing (not a prepared tfds dataset directory)")
        info = atomic.read_json(file, error=DatasetMetadataError)
        if name == "dataset_info.json":
            check_shard_lengths(info, file)
    try:
        return tfds.builder_from_directory(str(path))
    except Exception as err:  # noqa: BLE001 - tfds raises ParseError, ValueError, KeyError, ... for bad metadata
        raise DatasetMetadataError(f"{path}: cannot read the dataset's dataset_info.json/features.json "
                                   f"({type(err).__name__}: {err})") from None


MAX_SHARD_LENGTH = 2**63 - 1  # tfds stores shard lengths as int64


def check_shard_lengths(info: dict, file: Path) -> None:
    """Every split of a ``dataset_info.json`` has ``shardLengths``: a non-empty list of record counts (non-negative
    integers, as JSON numbers or decimal strings), checked before tfds slices by them (``"-3"`` would otherwise be
    a slicing message naming neither the file nor the dataset, and a missing list an empty split)."""
    name = info.get("name", "?")
    splits = info.get("splits", [])
    if not isinstance(splits, list):
        raise DatasetMetadataError(f"{file}: dataset {name!r}: 'splits' must be a list, got {type(splits).__name__}")
    for split in splits:
        label = split.get("name", "?") if isinstance(split, dict) else "?"
        lengths = split.get("shardLengths") if isinstance(split, dict) else None
        if not isinstance(lengths, list) or not lengths:
            raise DatasetMetadataError(f"{file}: dataset {name!r} split {label!r}: 'shardLengths' must be a non-empty "
                                       f"list of record counts, one per shard; got {json.dumps(lengths)[:80]}")
        for k, value in enumerate(lengths):
            text = str(value) if isinstance(value, (int, str)) and not isinstance(value, bool) else ""
            if not re.fullmatch(r"[0-9]+", text) or int(text) > MAX_SHARD_LENGTH:
                raise DatasetMetadataError(f"{file}: dataset {name!r} split {label!r}: shardLengths[{k}] is "
                                           f"{json.dumps(value)[:40]}, not a record count (an integer from 0 to "
                                           f"2**63 - 1)")


def shard_record_count(path: str, file_format: str) -> int | None:
    """The number of records one shard file holds (TFRecord: by its headers; array_record: its footer), or None
    for an array_record file whose footer cannot be read (a damaged shard: its records fail one by one, as counted
    skips, when they are read)."""
    if file_format == "tfrecord":
        return len(scan_tfrecord(path))
    if os.path.getsize(path) == 0:  # emptied: holds no record (the reader refuses files under 64 KiB)
        return 0
    from array_record.python.array_record_module import ArrayRecordReader

    try:
        reader = ArrayRecordReader(path)
        count = reader.num_records()
        reader.close()  # a damaged file raises here
    except RuntimeError:
        return None
    return int(count)


def check_shards_exist(dataset_path: Path, dataset: str, split: str, split_info) -> None:
    """Every shard file that ``dataset_info.json`` names for one split is there."""
    paths = [str(p) for p in split_info.filepaths]
    for path in paths:
        if not os.path.isfile(path):
            raise DatasetMetadataError(f"{path}: missing: dataset {dataset!r} split {split!r} has {len(paths)} "
                                       f"shard(s) by {Path(dataset_path) / 'dataset_info.json'}'s shardLengths")


def check_shard_counts(dataset_path: Path, dataset: str, split: str, split_info, file_format: str,
                       counts: Sequence[int | None] | None = None) -> None:
    """Every shard of one split holds as many records as ``dataset_info.json``'s ``shardLengths`` say: a shard
    emptied or grown (or a wrong length) would otherwise be read as fewer or more episodes, and the statistics
    would differ with no word. ``counts`` are the shards' record counts where already known (a TFRecord index)."""
    info_file = Path(dataset_path) / "dataset_info.json"
    paths = [str(p) for p in split_info.filepaths]
    lengths = [int(n) for n in split_info.shard_lengths]
    for k, (path, expected) in enumerate(zip(paths, lengths)):
        found = counts[k] if counts is not None else shard_record_count(path, file_format)
        if found is not None and found != expected:
            raise DatasetMetadataError(f"{path}: dataset {dataset!r} split {split!r}: the shard holds {found} "
                                       f"records, {info_file} says {expected} (shardLengths[{k}]); the shard or "
                                       "the metadata is damaged")


def check_shards_inside(dataset_path: Path, files) -> None:
    """Refuses shard paths outside the dataset directory (a ``filepathTemplate`` with ``../`` or a symlink out):
    reading a dataset never reads files elsewhere."""
    root = os.path.realpath(dataset_path)
    for file in files:
        if os.path.commonpath([root, os.path.realpath(file)]) != root:
            raise DatasetMetadataError(f"{Path(dataset_path) / 'dataset_info.json'}: shard {file} lies outside the "
                                       "dataset directory (check filepathTemplate)")


def _shard_files(split_info) -> list[tuple[str, int, int]]:
    """(file, first record, end) of each shard of one split, from its shard lengths."""
    try:
        paths = [str(p) for p in split_info.filepaths]
        lengths = [int(n) for n in split_info.shard_lengths]
    except Exception:  # noqa: BLE001 - only used to name a file in an error message
        return []
    out, start = [], 0
    for path, length in zip(paths, lengths):
        out.append((path, start, start + length))
        start += length
    return out


class EpisodeSource(Sequence):
    """Raw episodes of one prepared tfds dataset directory (``.../NAME/VERSION``), ``split`` or ``"all"`` splits.

    Items are nested dicts as tfds stores them: ``steps`` (a sequence of step dicts) and ``episode_metadata``.
    Images stay encoded (bytes). Picklable, so grain worker processes can hold one.
    """

    def __init__(self, path: str | os.PathLike, split: str = "train", *, verify_crc: bool = True):
        self.path = Path(path)
        self.split = split
        self.verify_crc = verify_crc
        if not (self.path / "dataset_info.json").is_file():
            raise DatasetNotFoundError(f"{self.path}: no dataset_info.json (not a prepared tfds dataset directory)")
        self._open()

    def _open(self, tfrecord_parts: list[TFRecordShards] | None = None) -> None:
        builder = open_builder(self.path)
        self.info = builder.info
        self.name = builder.info.name
        self.file_format = builder.info.file_format.value
        available = list(builder.info.splits)
        splits = available if self.split == "all" else [self.split]
        missing = [s for s in splits if s not in builder.info.splits]
        if missing:
            raise DatasetNotFoundError(f"{self.path}: no split {missing[0]!r}; available: {available}")
        self._split_files = [_shard_files(builder.info.splits[s]) for s in splits]
        for files in self._split_files:
            check_shards_inside(self.path, [file for file, _, _ in files])
        self._features = builder.info.features
        self._decoders = _image_skip_decoders(self._features)
        if self.file_format not in ("array_record", "tfrecord"):
            raise ValueError(f"{self.path}: file format {self.file_format!r} is not supported "
                             "(array_record or tfrecord)")
        for s in splits:
            check_shards_exist(self.path, self.name, s, builder.info.splits[s])
        if self.file_format == "tfrecord":
            self._parts = tfrecord_parts or [
                TFRecordShards(builder.info.splits[s].filepaths, verify_crc=self.verify_crc, dataset=self.name)
                for s in splits]
        if not getattr(self, "_counts_checked", False):  # once, not again in each worker process
            for s, part in zip(splits, self._parts if self.file_format == "tfrecord" else [None] * len(splits)):
                counts = part.file_counts() if part is not None else None  # TFRecord: from the index just scanned
                check_shard_counts(self.path, self.name, s, builder.info.splits[s], self.file_format, counts)
            self._counts_checked = True
        if self.file_format == "array_record":
            self._parts = [builder.as_data_source(s, decoders=self._decoders) for s in splits]
        self._offsets = [0]
        for part in self._parts:
            self._offsets.append(self._offsets[-1] + len(part))

    def __len__(self) -> int:
        return self._offsets[-1]

    def locate(self, index: int) -> tuple[int, int]:
        """Global episode index -> (part number, index inside that split)."""
        if not -len(self) <= index < len(self):
            raise IndexError(f"{self.name}: episode {index} out of range ({len(self)} episodes)")
        index %= len(self)
        for part, end in enumerate(self._offsets[1:]):
            if index < end:
                return part, index - self._offsets[part]
        raise AssertionError("unreachable")

    def __getitem__(self, index: int) -> dict[str, Any]:
        part, local = self.locate(index)
        try:
            if self.file_format == "array_record":
                return self._parts[part][local]  # tfds reads and deserializes
            return self._features.deserialize_example_np(self._parts[part][local], decoders=self._decoders)
        except CorruptRecordError as err:  # the shard's record number is not the episode number across shards
            raise CorruptRecordError(err.reason, dataset=self.name, episode=index, field="record",
                                     file=err.file) from None
        except DataError:
            raise
        except Exception as err:  # a corrupt record: say which one instead of a parser traceback
            raise CorruptRecordError(f"cannot read record: {type(err).__name__}: {err}", dataset=self.name,
                                     episode=index, field="record", file=self._file_of(part, local)) from None

    def _file_of(self, part: int, local: int) -> str:
        """The shard file that holds record ``local`` of split part ``part`` (the directory if unknown)."""
        for path, start, end in self._split_files[part]:
            if start <= local < end:
                return path
        return str(self.path)

    def raw_record(self, index: int) -> bytes:
        """The serialized tf.train.Example of one episode (TFRecord sources only)."""
        part, local = self.locate(index)
        if self.file_format != "tfrecord":
            raise ValueError(f"{self.path}: raw records are only kept for tfrecord sources")
        return self._parts[part][local]

    def __getstate__(self):
        # The tfds objects are rebuilt on unpickling; a TFRecord offset index travels along instead of a re-scan.
        tfrecord_parts = self._parts if self.file_format == "tfrecord" else None
        return {"path": self.path, "split": self.split, "verify_crc": self.verify_crc,
                "tfrecord_parts": tfrecord_parts, "_counts_checked": getattr(self, "_counts_checked", False)}

    def __setstate__(self, state):
        tfrecord_parts = state.pop("tfrecord_parts")
        self.__dict__.update(state)
        self._open(tfrecord_parts)


class StandardSource(Sequence):
    """``StandardEpisode`` per index of a registered dataset: raw episode + the registry's standardization.

    ``wrist=True`` also loads the wrist camera (``DatasetSpec.wrist_image_key``), checked against the dataset's
    ``features.json`` when opened, so a dataset without it fails with one line instead of every episode skipping.
    """

    def __init__(self, dataset: str | DatasetSpec, data_dir: str | os.PathLike, split: str = "train", *,
                 version: str | None = None, verify_crc: bool = True, wrist: bool = False):
        self.spec = spec = resolve(dataset, data_dir)
        self.wrist = bool(wrist)
        if self.wrist:
            self.spec.require_key("wrist_image_key")
        self.raw = EpisodeSource(rlds_layout.dataset_dir(spec, data_dir, version), split, verify_crc=verify_crc)
        if self.spec.check_features is not None:  # a declared dataset: its declaration against features.json
            self.spec.check_features(self.spec, self.raw.info.features, self.raw.path / "features.json")
        if self.wrist:
            check_input_feature(self.spec, self.raw.info.features, "wrist_image_key", "image",
                                self.raw.path / "features.json")

    def __len__(self) -> int:
        return len(self.raw)

    def __getitem__(self, index: int) -> StandardEpisode:
        return self.spec.standardize(self.raw[index], episode=index, wrist=self.wrist)


def check_input_feature(spec, features, field: str, kind: str, file: Path) -> None:
    """The dataset stores the optional input ``field`` (``wrist_image_key``/``proprio_key``) names, of ``kind``."""
    from motionvla_jax.data.errors import UnknownInputError

    key = spec.require_key(field)
    found = rlds_feature(features, key)
    if found is None or found[0] != kind:
        stored = "no such feature" if found is None else f"a {found[0]} feature {list(found[1])}"
        raise UnknownInputError(f"{file}: dataset {spec.name!r}: {field} {key!r} should be a step {kind} feature, "
                                f"the dataset has {stored}")


def open_dataset(dataset: str | DatasetSpec, data_dir: str | os.PathLike, split: str = "train",
                 **kwargs) -> Sequence[StandardEpisode]:
    """Standardized episodes of a dataset (its spec, or a name looked up here once) under ``data_dir``: tfds
    layout, or a declared LeRobot dataset (``wrist=True``: with the wrist camera)."""
    spec = resolve(dataset, data_dir)
    if spec.source_format == "lerobot":
        return LeRobotSource(spec, data_dir, split, **{k: v for k, v in kwargs.items() if k != "verify_crc"})
    return StandardSource(spec, data_dir, split, **kwargs)
