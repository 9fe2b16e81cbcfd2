"""TFRecord RLDS -> array_record, without TensorFlow or Beam: copy each serialized episode into an ArrayRecord
file (``group_size:1`` for random access), copy ``features.json`` and rewrite ``dataset_info.json``.

Shard names follow tfds' default template ``{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}``, one output shard per
input shard, so the result is a normal tfds directory that ``builder_from_directory(...).as_data_source()`` reads.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
from collections.abc import Iterable
from pathlib import Path

from motionvla_jax import atomic
from motionvla_jax.progress import progress as make_progress
from motionvla_jax.data.sources import (TFRecordShards, check_shard_counts, check_shards_exist, check_shards_inside,
                                         open_builder, scan_tfrecord, tfrecord_frame)

FORMAT_SUFFIX = {"array_record": "array_record", "tfrecord": "tfrecord"}


def shard_name(dataset: str, split: str, file_format: str, shard: int, num_shards: int) -> str:
    return f"{dataset}-{split}.{FORMAT_SUFFIX[file_format]}-{shard:05d}-of-{num_shards:05d}"


def rewrite_dataset_info(src_dir: Path, dst_dir: Path, file_format: str, shard_lengths: dict[str, list[int]]) -> None:
    """Copy ``dataset_info.json`` setting ``fileFormat`` and each split's ``shardLengths``; copy ``features.json``.

    Both are written atomically: readers trust them, and ``dataset_info.json`` is what marks a directory as a
    prepared dataset.
    """
    info = atomic.read_json(src_dir / "dataset_info.json")
    info["fileFormat"] = file_format
    for split in info.get("splits", []):
        if split["name"] in shard_lengths:
            split["shardLengths"] = [str(n) for n in shard_lengths[split["name"]]]
            split["filepathTemplate"] = "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}"
            split.pop("numBytes", None)  # byte counts of the old files no longer hold
    if src_dir.resolve() != dst_dir.resolve():
        atomic.write_bytes(dst_dir / "features.json", (src_dir / "features.json").read_bytes())
    atomic.write_text(dst_dir / "dataset_info.json", json.dumps(info, indent=2))


def prepare_output_dir(dst: Path, *, stream=None) -> None:
    """Refuses a finished dataset at ``dst``; removes a half-written one (no ``dataset_info.json``, which is
    always written last) so it is rebuilt from scratch; clears partial directories of killed writers."""
    stream = stream if stream is not None else sys.stderr
    if (dst / "dataset_info.json").exists():
        raise ValueError(f"{dst}: already holds a prepared dataset; remove it or choose another --out-dir")
    if dst.is_dir():
        print(f"{dst}: half-written output of an interrupted run (no dataset_info.json): replacing it",
              file=stream)
        shutil.rmtree(dst)
    elif dst.exists():
        raise FileExistsError(f"{dst}: exists and is not a directory")
    for stale in atomic.remove_stale_partials(dst):
        print(f"removed {stale} (left by an interrupted run)", file=stream)


def convert_tfrecord_to_array_record(src_dir: str | os.PathLike, dst_dir: str | os.PathLike, *,
                                     progress_every_s: float = 2.0, stream=None) -> dict[str, list[int]]:
    """Convert one prepared TFRecord dataset directory (``.../NAME/VERSION``) into array_record at ``dst_dir``.

    Returns the shard lengths per split. Refuses to overwrite an existing prepared directory; replaces a
    half-written one (see ``prepare_output_dir``).
    """
    from array_record.python.array_record_module import ArrayRecordWriter

    src, dst = Path(src_dir), Path(dst_dir)
    info = atomic.read_json(src / "dataset_info.json")
    source_format = info.get("fileFormat", "tfrecord")  # older releases omit it; tfrecord was the only format
    if source_format != "tfrecord":
        raise ValueError(f"{src}: fileFormat is {source_format!r}; convert reads tfrecord datasets")
    prepare_output_dir(dst, stream=stream)
    builder = open_builder(src)
    name = builder.info.name
    splits = {s: [str(p) for p in builder.info.splits[s].filepaths] for s in builder.info.splits}
    for split, paths in splits.items():
        check_shards_inside(src, paths)
        check_shards_exist(src, name, split, builder.info.splits[split])
    counts = {split: [len(scan_tfrecord(p)) for p in paths] for split, paths in splits.items()}
    for split, split_counts in counts.items():  # a shard emptied or grown is refused, never converted as it is
        check_shard_counts(src, name, split, builder.info.splits[split], "tfrecord", split_counts)
    total = sum(sum(split_counts) for split_counts in counts.values())
    lengths: dict[str, list[int]] = {}
    # Built in DST.partial-PID-X and renamed into place at the end: a kill leaves no directory that looks finished.
    with atomic.atomic_dir(dst) as work, make_progress(total, f"convert {name}", every_s=progress_every_s,
                                                       stream=stream, unit="episode") as progress:
        for split, paths in splits.items():
            lengths[split] = []
            for shard, path in enumerate(paths):
                records = TFRecordShards([path], verify_crc=True, dataset=name)
                out = work / shard_name(name, split, "array_record", shard, len(paths))
                writer = ArrayRecordWriter(str(out), "group_size:1")
                for i in range(len(records)):
                    writer.write(records[i])
                    progress.update()
                writer.close()
                lengths[split].append(len(records))
        rewrite_dataset_info(src, work, "array_record", lengths)
    return lengths


def write_tfrecord_shards(records: Iterable[bytes], dst_dir: Path, dataset: str, split: str,
                          num_shards: int) -> list[int]:
    """Write serialized examples as ``num_shards`` TFRecord files (contiguous, near-equal); returns shard lengths."""
    records = list(records)
    bounds = [round(i * len(records) / num_shards) for i in range(num_shards + 1)]
    lengths = []
    for shard in range(num_shards):
        chunk = records[bounds[shard]:bounds[shard + 1]]
        atomic.write_bytes(dst_dir / shard_name(dataset, split, "tfrecord", shard, num_shards),
                           b"".join(tfrecord_frame(record) for record in chunk))
        lengths.append(len(chunk))
    return lengths
