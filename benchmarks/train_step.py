"""The real training loop's speed on this machine: tokens/s, MFU against a matmul peak measured in the same run, and
the share of step time spent waiting for data; the sharded step (FSDP over 8 host devices) against the unsharded one.

    .venv/bin/python benchmarks/train_step.py [--steps 12] [--configs tiny,mid] [--devices 1,8]
    .venv/bin/python benchmarks/train_step.py --platform gpu --configs 0.5b,1.5b,3b --devices 1   (gpu_suite.sh)

Each (config, device count) runs ``motionvla_jax.train.loop.train`` in its own process (the host device count is
fixed when jax starts) on a fixture dataset in the real LIBERO schema, and reports the median over the logged
steps after the first (compile). ``mid`` is a 512-wide, 8-layer Qwen2 with the tiny vision towers; ``0.5b``,
``1.5b``, ``3b`` are the finetuning presets themselves (bf16, the real towers at 224 px), two micro-batches per
device per step. The data pipeline is the real one (decode, augment, label, tokenize). Goals: >= 50% of the in-run
peak (on a GPU: >= 45% of the bf16 datasheet peak at 3B), data wait < 5% of step time.
Ratios printed are sharded / unsharded tokens/s of the same config in this run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path


def _config(name: str, data_dir: str, steps: int):
    from motionvla_jax.train import presets

    real = name not in ("tiny", "mid")
    base = presets.get(f"{name}-finetune-libero_spatial" if real else "tiny-finetune-libero_spatial")
    if real:
        import jax

        base = base.replace(batch_size=2 * base.micro_batch_per_device * jax.device_count())
    config = base.replace(data=dataclasses.replace(base.data, data_dir=data_dir), steps=steps,
                          log=dataclasses.replace(base.log, progress=False, tensorboard=False),
                          checkpoint=dataclasses.replace(base.checkpoint, every=10**9))
    if name == "mid":
        llm = config.model.llm.replace(hidden=512, layers=8, heads=8, kv_heads=2, head_dim=64, mlp=1536)
        config = config.replace(model=config.model.replace(llm=llm))
    return config


def _child(args) -> None:
    """One measurement in this process: train, then print the summary as JSON on the last line."""
    import logging

    logging.disable(logging.WARNING)
    from motionvla_jax.train.loop import train
    from motionvla_jax.train.metrics import latest_rows, read_metrics

    with tempfile.TemporaryDirectory() as work:
        train(_config(args.child, args.data_dir, args.steps), work)
        rows = latest_rows(read_metrics(work))[1:]  # the first logged step includes compilation
    summary = {key: statistics.median(r[key] for r in rows)
               for key in ("step_time_s", "tokens_per_s", "mfu", "data_wait_share")}
    summary["samples_per_s"] = _config(args.child, args.data_dir, args.steps).batch_size / summary["step_time_s"]
    print(json.dumps(summary))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=12)
    parser.add_argument("--configs", default="tiny,mid")
    parser.add_argument("--devices", default="1,8")
    parser.add_argument("--platform", choices=("cpu", "gpu"), default="cpu",
                        help="cpu: host devices (MFU against an in-run matmul peak); gpu: the visible GPUs (MFU "
                             "against the vendor's bf16 peak)")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    parser.add_argument("--data-dir", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        _child(args)
        return
    from motionvla_jax.data import fixtures

    with tempfile.TemporaryDirectory() as root:
        fixtures.write_fixture("libero_spatial_no_noops", root, num_episodes=8, seed=0, num_steps=(20, 30))
        results: dict[tuple[str, int], dict] = {}
        peak = "bf16 datasheet" if args.platform == "gpu" else "in-run matmul"
        for name in args.configs.split(","):
            for devices in (int(d) for d in args.devices.split(",")):
                env = {**os.environ, "JAX_PLATFORMS": "cpu",
                       "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices}"}
                if args.platform == "gpu":
                    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
                    env.update(JAX_PLATFORMS="cuda", CUDA_VISIBLE_DEVICES=",".join(map(str, range(devices))))
                out = subprocess.run([sys.executable, __file__, "--child", name, "--data-dir", root, "--steps",
                                      str(args.steps)], env=env, capture_output=True, text=True, check=False)
                if out.returncode:
                    raise SystemExit(f"{name} on {devices} device(s) failed:\n{out.stderr[-3000:]}")
                results[(name, devices)] = json.loads(out.stdout.strip().splitlines()[-1])
                r = results[(name, devices)]
                print(f"{name:>5} x{devices} devices: {r['tokens_per_s']:8.0f} tok/s, step {r['step_time_s']:.3f} s, "
                      f"MFU {100 * r['mfu']:.1f}% of the {peak} peak, data wait "
                      f"{100 * r['data_wait_share']:.1f}%, consumes {r['samples_per_s']:.1f} samples/s")
        for name in args.configs.split(","):
            counts = sorted(d for n, d in results if n == name)
            if len(counts) > 1:
                base, top = results[(name, counts[0])], results[(name, counts[-1])]
                print(f"{name}: sharded ({counts[-1]} devices) / unsharded ({counts[0]}) tokens/s = "
                      f"{top['tokens_per_s'] / base['tokens_per_s']:.2f}x")


if __name__ == "__main__":
    main()
