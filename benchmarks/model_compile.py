"""Trace + compile time of the jitted train step against model depth: scanned layers against unrolled ones.

For each depth, builds the VLA (tiny vision towers, a small-width Qwen2 of that depth) abstractly, then
``jax.jit(jax.value_and_grad(loss_fn))`` is lowered (trace + StableHLO) and compiled for abstract params and a
batch (nothing is allocated or run), once with ``scan_layers=True`` (one ``lax.scan`` over the stacked layers) and
once with ``scan_layers=False`` (the same stacked params, one traced copy per layer: the unrolled baseline), in
the same process. Prints seconds per phase and the unrolled / scanned ratio. ``--preset 3b`` (or 0.5b, 1.5b) adds
the real VLA preset at its full depth, both ways.

Each lower + compile runs in a fresh subprocess (no caches shared between cases, memory returned after each), with
a wall-clock limit (``--limit``, default 1200 s): a case past it is reported as stopped at that time. Seconds are
wall clock and process CPU time (all threads). On a shared machine the CPU seconds are the steadier
measure: compilation is mostly single-threaded, and wall time then counts the waits for a core.

    .venv/bin/python benchmarks/model_compile.py [--depths 2,8,24 --hidden 128 --seq 64 --remat dots --preset 3b
                                                  --limit 1200]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time


def _abstract_batch(cfg, batch: int, seq: int):
    import jax
    import jax.numpy as jnp

    from motionvla_jax.batch import Batch

    s = cfg.dino.image_size

    def shape(*dims, dtype):
        return jax.ShapeDtypeStruct(dims, dtype)

    return Batch(
        images=shape(batch, s, s, 3, dtype=jnp.uint8), tokens=shape(batch, seq, dtype=jnp.int32),
        lengths=shape(batch, dtype=jnp.int32), loss_mask=shape(batch, seq, dtype=jnp.bool_),
        actions=shape(batch, 7, dtype=jnp.float32), motion_codes=shape(batch, 6, dtype=jnp.int8),
        dataset_index=shape(batch, dtype=jnp.int32),
    )


def compile_seconds(cfg, *, batch: int, seq: int, max_targets: int | None) -> dict[str, float]:
    """Wall and CPU seconds of trace + lower and of compile, and the HLO text size, of the VLA train step."""
    import jax
    from flax import nnx

    from motionvla_jax.models.vla import VLA, loss_fn
    from motionvla_jax.train.config import OptimConfig
    from motionvla_jax.train.state import trainable_predicate

    abstract = nnx.eval_shape(lambda: VLA(cfg, nnx.Rngs(0)))
    graphdef, params, rest = nnx.split(abstract, trainable_predicate(cfg, OptimConfig()), ...)

    def loss(params, rest, batch):
        return loss_fn(nnx.merge(graphdef, params, rest), batch, max_targets=max_targets)

    step = jax.jit(jax.value_and_grad(loss, has_aux=True))
    start, cpu_start = time.perf_counter(), time.process_time()
    lowered = step.lower(params, rest, _abstract_batch(cfg, batch, seq))
    traced, cpu_traced = time.perf_counter(), time.process_time()
    lowered.compile()
    done, cpu_done = time.perf_counter(), time.process_time()
    return {"trace": traced - start, "compile": done - traced, "total": done - start,
            "cpu_trace": cpu_traced - cpu_start, "cpu_compile": cpu_done - cpu_traced, "cpu_total": cpu_done - cpu_start,
            "hlo_chars": len(lowered.as_text())}


def _cases(args) -> list[tuple[str, object]]:
    from motionvla_jax.models.qwen2 import QwenConfig
    from motionvla_jax.models.vla import VLAConfig

    tiny = VLAConfig.preset("tiny")
    width = args.hidden
    cases = []
    for depth in (int(d) for d in args.depths.split(",")):
        llm = QwenConfig(hidden=width, layers=depth, heads=4, kv_heads=2, head_dim=width // 4, mlp=3 * width,
                         vocab=1024)
        cases.append((f"small LLM depth {depth}", tiny.replace(llm=llm, action_begin=512)))
    if args.preset:
        full = VLAConfig.preset(args.preset)
        cases.append((f"VLA {args.preset} (LLM depth {full.llm.layers})", full))
    return cases


def _one(args) -> int:
    """Child process: lower + compile one case, print its numbers as one JSON line."""
    index, scan = args.one
    _, cfg = _cases(args)[index]
    cfg = cfg.with_precision(dtype=cfg.llm.dtype, param_dtype=cfg.llm.param_dtype, remat=args.remat,
                             scan_layers=bool(scan))
    result = compile_seconds(cfg, batch=args.batch, seq=args.seq, max_targets=args.max_targets or None)
    print("RESULT " + json.dumps(result), flush=True)
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--depths", default="2,8,24", help="comma-separated LLM depths of the small-width model")
    parser.add_argument("--hidden", type=int, default=128)
    parser.add_argument("--seq", type=int, default=64)
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--remat", default="dots", choices=("none", "full", "dots"))
    parser.add_argument("--max-targets", type=int, default=16, help="gathered-target loss (0: full logits)")
    parser.add_argument("--preset", default="", help="also the real VLA preset at full depth (0.5b, 1.5b, 3b)")
    parser.add_argument("--limit", type=float, default=1200.0, help="wall-clock seconds allowed per case")
    parser.add_argument("--one", type=int, nargs=2, metavar=("CASE", "SCAN"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.one:
        return _one(args)

    import jax
    from tqdm import tqdm

    cases = _cases(args)
    print(f"jax {jax.__version__} on {jax.devices()[0].device_kind}, {os.cpu_count()} CPUs, load average "
          f"{os.getloadavg()[0]:.1f}; train step = jit(value_and_grad(loss_fn, max_targets={args.max_targets or None})), "
          f"remat {args.remat}, batch {args.batch} x seq {args.seq}; the small LLM: hidden {args.hidden}, "
          f"mlp {3 * args.hidden}, vocab 1024, tiny vision towers; limit {args.limit:.0f} s per case", flush=True)

    def cell(r):
        if r is None:
            return f"stopped at the {args.limit:.0f} s limit".ljust(42)
        return f"{r['trace']:6.2f} + {r['compile']:7.2f} = {r['total']:7.2f} (CPU {r['cpu_total']:7.2f})"

    header = (f"{'model':32s} | {'scanned s: trace + compile = total':42s} | {'unrolled s: trace + compile = total':42s} "
              f"| unrolled / scanned (wall, CPU) | HLO chars scanned / unrolled")
    lines = []
    progress = tqdm(total=2 * len(cases), desc="lower+compile", unit="case")
    for index, (name, _) in enumerate(cases):
        runs = {}
        for scan in (1, 0):
            command = [sys.executable, os.path.abspath(__file__), *(argv if argv is not None else sys.argv[1:]),
                       "--one", str(index), str(scan)]
            try:
                out = subprocess.run(command, capture_output=True, text=True, timeout=args.limit, check=True).stdout
                runs[scan] = json.loads(out.split("RESULT ", 1)[1])
            except subprocess.TimeoutExpired:
                runs[scan] = None
            progress.update(1)
        s_run, u_run = runs[1], runs[0]
        line = f"{name:32s} | {cell(s_run)} | {cell(u_run)}"
        if s_run and u_run:
            line += (f" | {u_run['total'] / s_run['total']:5.2f}x, {u_run['cpu_total'] / s_run['cpu_total']:5.2f}x"
                     f"              | {s_run['hlo_chars']:,} / {u_run['hlo_chars']:,}")
        elif s_run:
            line += f" | > {args.limit / s_run['total']:5.1f}x (wall)"
        lines.append(line)
        tqdm.write(line)
    progress.close()
    print(header)
    print("\n".join(lines))
    print(f"load average at the end {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
