"""Input pipeline throughput: samples/s at 224 px with augmentation, motion labels and tokenization.

Runs the grain pipeline with 0, 1 and 2 worker processes and, in the same run, a plain Python loop doing the same
per-sample work (``SampleLoader.record`` over the same rows: episode load + labels once per episode, image decode,
crop/resize, color augmentation, normalization, prompt tokenization, padding). Prints samples/s, samples/s per core
used, and the ratio to the plain loop. Goal: >= 200 samples/s per core.

    .venv/bin/python benchmarks/data_throughput.py [--episodes 24 --steps 40 --batch 32 --batches 20]

The fixture images are the datasets' real sizes (224x224 to 256x256 JPEG), written to a temporary directory.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
import time

DATASETS = ("jaco_play", "libero_goal_no_noops", "bridge_orig", "taco_play")


def _cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def plain_loop(pipe, num_samples: int) -> tuple[float, float]:
    """(samples/s, samples per CPU-second) of a single-process loop over the same rows with the same per-record
    work and RNG draws."""
    import grain

    loader = pipe.loader
    pool = grain.experimental.RngPool(pipeline_record_seed(pipe))
    rows = [tuple(int(v) for v in pipe.rows[i]) for i in range(num_samples)]
    loader.record(*rows[0], pool.acquire_rng(0))  # prompt builder + first episode: not the steady state
    start, cpu = time.perf_counter(), time.process_time()
    for i, (d, e, t) in enumerate(rows):
        rng = pool.acquire_rng(i)
        loader.record(d, e, t, rng)
        pool.release_rng(rng)
        if (i + 1) % 200 == 0:
            rate = (i + 1) / (time.perf_counter() - start)
            print(f"  plain loop: {i + 1}/{num_samples} samples ({rate:.0f}/s, ETA "
                  f"{(num_samples - i - 1) / rate:.0f} s)", file=sys.stderr)
    return num_samples / (time.perf_counter() - start), num_samples / (time.process_time() - cpu)


def pipeline_record_seed(pipe) -> int:
    from motionvla_jax.data.pipeline import record_seed

    return record_seed(pipe.config.seed, len(pipe.plans))


def pipeline_rate(config, num_batches: int) -> tuple[float, float, float | None]:
    """(samples/s over ``num_batches`` after the first batch, seconds to the first batch, samples per CPU-second
    of this process when it does all the work, i.e. without workers)."""
    from motionvla_jax.data import pipeline

    pipe = pipeline.build_pipeline(config)
    it = iter(pipe)
    start = time.perf_counter()
    next(it)
    startup = time.perf_counter() - start
    start, cpu = time.perf_counter(), time.process_time()
    for k in range(num_batches):
        next(it)
        if (k + 1) % 5 == 0:
            rate = (k + 1) * config.batch_size / (time.perf_counter() - start)
            print(f"  workers={config.num_workers}: {k + 1}/{num_batches} batches ({rate:.0f} samples/s)",
                  file=sys.stderr)
    rate = num_batches * config.batch_size / (time.perf_counter() - start)
    cpu_rate = num_batches * config.batch_size / (time.process_time() - cpu) if config.num_workers == 0 else None
    it.close()
    return rate, startup, cpu_rate


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=24, help="episodes per dataset")
    parser.add_argument("--steps", type=int, default=40, help="steps per episode")
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--batches", type=int, default=20, help="timed batches per configuration")
    parser.add_argument("--workers", default="0,1,2", help="worker counts to measure")
    parser.add_argument("--read-threads", type=int, default=1)
    parser.add_argument("--crc", action="store_true",
                        help="instead: the cost of verifying TFRecord crc32c on every read (TFRecord fixtures, "
                             "records read and the 0-worker pipeline, with and without the check, in one run)")
    args = parser.parse_args(argv)
    if args.crc:
        return crc_cost(args)

    import logging

    logging.basicConfig(level=logging.WARNING)
    from motionvla_jax.data import fixtures, pipeline

    with tempfile.TemporaryDirectory(prefix="motionvla_bench_") as data_dir:
        start = time.perf_counter()
        for i, name in enumerate(DATASETS):
            fixtures.write_fixture(name, data_dir, num_episodes=args.episodes, seed=i, num_steps=args.steps)
            print(f"fixture {i + 1}/{len(DATASETS)} {name} written ({time.perf_counter() - start:.0f} s)",
                  file=sys.stderr)
        config = pipeline.PipelineConfig(datasets=DATASETS, data_dir=data_dir, stage="finetune",
                                         batch_size=args.batch, seq_len=128, augment=True,
                                         read_threads=args.read_threads, log_every_s=3600.0)
        num_samples = args.batch * args.batches
        plain, plain_cpu = plain_loop(pipeline.build_pipeline(config), num_samples)
        results = []
        for workers in (int(w) for w in args.workers.split(",")):
            results.append((workers, *pipeline_rate(dataclasses.replace(config, num_workers=workers),
                                                    args.batches)))

    cores = _cores()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"\ndata throughput, 224 px, augment + motion labels + tokens (finetune), batch {args.batch}, "
          f"{num_samples} samples per row, {cores} CPU cores, load average {load:.1f} at the end")
    print("samples/s is wall clock; per CPU-s is samples per CPU-second of the one process doing all the work "
          "(the per-core rate, independent of other load on the machine)")
    print(f"{'run':<22}{'samples/s':>11}{'per core':>10}{'per CPU-s':>11}{'vs plain':>10}{'startup s':>11}")
    print(f"{'plain loop (1 proc)':<22}{plain:>11.1f}{plain:>10.1f}{plain_cpu:>11.1f}{1.0:>10.2f}{'-':>11}")
    for workers, rate, startup, cpu_rate in results:
        used = max(1, min(workers, cores))
        cpu_text = f"{cpu_rate:.1f}" if cpu_rate is not None else "-"
        print(f"{f'grain, {workers} workers':<22}{rate:>11.1f}{rate / used:>10.1f}{cpu_text:>11}"
              f"{rate / plain:>10.2f}{startup:>11.1f}")
    best = max([plain_cpu] + [c for *_, c in results if c is not None])
    print(f"goal >= 200 samples/s per core: {best:.0f} per CPU-second -> {'met' if best >= 200 else 'NOT met'}")
    return 0


def crc_cost(args) -> int:
    """Records/s of the TFRecord reader and samples/s of the pipeline (0 workers) with and without the crc32c
    check of every record, measured alternately in the same run."""
    import logging

    logging.basicConfig(level=logging.WARNING)
    from motionvla_jax.data import fixtures, pipeline
    from motionvla_jax.data.sources import StandardSource

    names = DATASETS
    with tempfile.TemporaryDirectory(prefix="motionvla_bench_crc_") as data_dir:
        for i, name in enumerate(names):
            fixtures.write_fixture(name, data_dir, num_episodes=args.episodes, seed=i, num_steps=args.steps,
                                   file_format="tfrecord")
        read = {True: [], False: []}
        megabytes = 0.0
        for repeat in range(5):
            for verify in (True, False):
                count, size, start = 0, 0, time.process_time()
                for name in names:
                    source = StandardSource(name, data_dir, "train", verify_crc=verify).raw
                    for part in source._parts:
                        for i in range(len(part)):
                            size += len(part[i])
                            count += 1
                read[verify].append(count / (time.process_time() - start))
                megabytes = size / 2**20
        config = pipeline.PipelineConfig(datasets=names, data_dir=data_dir, stage="finetune", batch_size=args.batch,
                                         seq_len=128, augment=True, read_threads=args.read_threads,
                                         log_every_s=3600.0)
        rates = {True: [], False: []}
        for repeat in range(3):
            for verify in (True, False):
                sources = {name: StandardSource(name, data_dir, "train", verify_crc=verify) for name in names}
                pipe = pipeline.build_pipeline(config, sources=sources)
                it = iter(pipe)
                next(it)
                start = time.process_time()  # CPU seconds of this process: robust to other load on the machine
                for _ in range(args.batches):
                    next(it)
                rates[verify].append(args.batches * args.batch / (time.process_time() - start))
                it.close()
                print(f"  pipeline crc={'on' if verify else 'off'} run {repeat + 1}: {rates[verify][-1]:.1f} "
                      "samples per CPU-second", file=sys.stderr)
    best = {k: max(v) for k, v in read.items()}
    print(f"\nTFRecord crc32c cost, {len(names)} datasets x {args.episodes} episodes x {args.steps} steps "
          f"({megabytes:.1f} MiB of records per pass), best of 5 alternating passes")
    print("rates are per CPU-second of this process (robust to other load on the machine)")
    print(f"record reads: verify on {best[True]:.0f} records/s, off {best[False]:.0f} records/s "
          f"({100 * (1 - best[True] / best[False]):.1f}% slower with the check)")
    pipe_best = {k: max(v) for k, v in rates.items()}
    print(f"pipeline, 0 workers, batch {args.batch}: verify on {pipe_best[True]:.1f} samples/s, off "
          f"{pipe_best[False]:.1f} samples/s (ratio {pipe_best[True] / pipe_best[False]:.3f}); goal >= 200 "
          f"samples/s per core: {'met' if pipe_best[True] >= 200 else 'NOT met'} with the check")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
