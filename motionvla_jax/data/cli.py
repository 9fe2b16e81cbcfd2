"""`motionvla data ...`: convert TFRecord RLDS to array_record, compute dataset statistics (and `inspect`)."""

from __future__ import annotations

import argparse
import importlib.util

from motionvla_jax import flags


def register(subparsers) -> None:
    parser = subparsers.add_parser("data", help="read, convert and summarize RLDS datasets")
    commands = parser.add_subparsers(dest="command", required=True)

    convert = commands.add_parser("convert", help="TFRecord RLDS dataset -> array_record (random access)")
    _dataset_arguments(convert)
    convert.add_argument("--out-dir", required=True, help="output data dir; writes OUT_DIR/NAME/VERSION/")
    convert.set_defaults(func=run_convert)

    stats = commands.add_parser("stats", help="action statistics (q01/q99/mean/std/min/max), cached")
    _dataset_arguments(stats)
    stats.add_argument("--out", help="write dataset_statistics.json here (a file or a directory); without --out "
                                     "the JSON is printed to stdout")
    stats.add_argument("--split", default="all", help="split to summarize, or 'all' (default, like OpenVLA)")
    stats.add_argument("--no-cache", action="store_true", help="recompute even if a cached result exists")
    stats.add_argument("--skip-bad-episodes", action="store_true",
                       help="leave out episodes with bad content (counted) instead of failing")
    stats.set_defaults(func=run_stats)

    fixture = commands.add_parser("fixture", help="write a tiny dataset in NAME's real raw schema (for demos, tests)")
    _dataset_arguments(fixture, version=False)
    fixture.add_argument("--episodes", type=flags.positive_int, default=3, help="episodes in the first split (default 3)")
    fixture.add_argument("--format", choices=("array_record", "tfrecord"), default="array_record",
                         help="file format: array_record (random access, default) or tfrecord (as the OXE "
                              "releases ship)")
    fixture.add_argument("--seed", type=flags.seed, default=0, help="random seed of the generated episodes (default 0)")
    fixture.set_defaults(func=run_fixture)

    if importlib.util.find_spec("motionvla_jax.data.inspect_cli") is not None:
        from motionvla_jax.data.inspect_cli import register_inspect

        register_inspect(commands)


def _dataset_arguments(parser: argparse.ArgumentParser, *, version: bool = True) -> None:
    parser.add_argument("name", help="registered dataset name (docs/data.md), or one declared in "
                                        "DATA_DIR/NAME/motionvla_dataset.json (docs/own_data.md)")
    parser.add_argument("--data-dir", required=True, help="tfds data dir holding NAME/VERSION/")
    if version:
        parser.add_argument("--version", help="dataset version (default: the release version in the registry)")


def run_convert(args: argparse.Namespace) -> int:
    from pathlib import Path

    from motionvla_jax.data.convert_format import convert_tfrecord_to_array_record
    from motionvla_jax.data.sources import dataset_dir

    src = dataset_dir(args.name, args.data_dir, args.version)
    dst = Path(args.out_dir) / args.name / src.name
    lengths = convert_tfrecord_to_array_record(src, dst)
    total = sum(sum(v) for v in lengths.values())
    print(f"wrote {total} episodes ({', '.join(f'{k}: {sum(v)}' for k, v in lengths.items())}) to {dst}")
    return 0


def run_stats(args: argparse.Namespace) -> int:
    import json
    import sys

    import os

    from motionvla_jax.data.stats import dataset_statistics, save_dataset_statistics
    from motionvla_jax.parallel import distributed

    # Under a multi-host launch every process reads its own episodes (data.stats_sharded); process 0 reports.
    process = 0
    if distributed.process_group_from_env() is not None or int(os.environ.get("SLURM_NTASKS", "1") or 1) > 1:
        process, _ = distributed.initialize(auto_detect=True)
    entry = dataset_statistics(args.name, args.data_dir, split=args.split, version=args.version,
                               use_cache=not args.no_cache, skip_bad_episodes=args.skip_bad_episodes)
    if process:
        return 0
    if args.out:
        print(f"wrote {save_dataset_statistics({args.name: entry}, args.out)}")
    else:
        print("no --out: printing dataset_statistics.json to stdout", file=sys.stderr)
        print(json.dumps({args.name: entry}, indent=2))
    return 0


def run_fixture(args: argparse.Namespace) -> int:
    from motionvla_jax.data.fixtures import write_fixture

    fixture = write_fixture(args.name, args.data_dir, num_episodes=args.episodes, seed=args.seed,
                            file_format=args.format)
    counts = ", ".join(f"{split}: {len(truth)}" for split, truth in fixture.truth.items())
    print(f"wrote {args.format} fixture ({counts}) to {fixture.path}")
    return 0
