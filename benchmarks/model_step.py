"""Qwen2 speed on this machine: JAX (ours) against HF PyTorch on the same mid-size config, in one run.

Measures (1) forward+backward training-step tokens/s of both, with our achieved FLOP/s as a fraction of
a matmul peak measured here, and (2) greedy decode tokens/s of ``models.generate`` against HF
``generate``. Goals: train step >= 1.0x PyTorch and >= 50% of peak; decode >= 2x HF.

    .venv/bin/python benchmarks/model_step.py [--hidden 512 --layers 8 --seq 512 --batch 1 --repeats 5 --threads 1]

The PyTorch baseline runs at its best thread count (1 and the default are both tried unless --threads 1).
``--threads 1`` pins the whole process (both frameworks) to one core: the steadiest comparison on a
shared machine. The JAX step is timed in three forms in the same run, interleaved run by run so a change in the
machine's load hits all of them alike: the model as shipped (scanned layers, kernel gradients as plain GEMMs on
CPU), the same with the layers unrolled (``scan_layers=False``), and the scanned model with the kernel gradients
left to XLA's default (``jnp.dot`` in ``Linear``: the state before that change). ``--profile DIR`` also writes a
``jax.profiler`` trace of the shipped step and prints its 25 most expensive XLA ops. Both sides do the same work: forward, mean cross-entropy over the same targets
in float32, backward to every parameter, no optimizer; one warm-up run, then the median of ``--repeats``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time


def _timed(fn, repeats: int, label: str) -> float:
    """Median seconds of ``fn()`` over ``repeats`` runs after one warm-up run (compile)."""
    start = time.perf_counter()
    fn()
    print(f"  {label}: warm-up/compile {time.perf_counter() - start:.1f}s", file=sys.stderr)
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
        print(f"  {label}: run {i + 1}/{repeats} {times[-1]:.3f}s", file=sys.stderr)
    return statistics.median(times)


def _timed_torch_best(fn, repeats: int, label: str, default_threads_allowed: bool = True) -> tuple[float, int]:
    """The baseline at its best thread count: 1 thread and torch's default are both tried.

    On a busy 2-core machine torch's OpenMP pool can be several times slower with 2 threads than with 1.
    """
    import torch

    default = torch.get_num_threads()
    results = {}
    for threads in sorted({1, default} if default_threads_allowed else {1}):
        torch.set_num_threads(threads)
        results[threads] = _timed(fn, repeats, f"{label} ({threads} thread{'s' * (threads > 1)})")
    torch.set_num_threads(default)
    best = min(results, key=results.get)
    return results[best], best


def _timed_interleaved(fns: dict, repeats: int, label: str) -> dict[str, float]:
    """Median seconds of each ``fns[name]()``, one warm-up each, then ``repeats`` rounds running every one once."""
    for name, fn in fns.items():
        start = time.perf_counter()
        fn()
        print(f"  {label} [{name}]: warm-up/compile {time.perf_counter() - start:.1f}s", file=sys.stderr)
    times: dict[str, list[float]] = {name: [] for name in fns}
    for i in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
        print(f"  {label}: round {i + 1}/{repeats} " + ", ".join(f"{n} {t[-1]:.3f}s" for n, t in times.items()),
              file=sys.stderr)
    return {name: statistics.median(t) for name, t in times.items()}


def describe_op(hlo_text: str, name: str) -> str:
    """Shape, opcode, dot dimensions and the JAX op it came from, for the instruction ``name`` of optimized HLO."""
    import re

    m = re.search(r"%" + re.escape(name) + r" = (\S+) (\w[\w-]*)\(([^\n]*)", hlo_text)
    if m is None:
        return ""
    shape, opcode, rest = m.groups()
    dims = " ".join(re.findall(r"(?:lhs|rhs)_contracting_dims=\{[\d,]*\}", rest))
    origin = re.search(r'op_name="([^"]*)"', rest)
    where = "/".join(origin.group(1).split("/")[-3:]) if origin else ""
    return f"{opcode} {shape} {dims} [{where}]".replace("  ", " ")


def top_xla_ops(trace_dir: str, steps: int, top: int = 25) -> list[tuple[float, int, str]]:
    """(ms per step, calls per step, op name) of the XLA thunks in a ``jax.profiler`` trace, most expensive first."""
    import collections
    import glob

    import jax

    (path,) = glob.glob(os.path.join(trace_dir, "**", "*.xplane.pb"), recursive=True)[-1:]
    total: collections.Counter = collections.Counter()
    calls: collections.Counter = collections.Counter()
    for plane in jax.profiler.ProfileData.from_file(path).planes:
        for line in plane.lines:
            if not line.name.startswith("tf_XLA"):
                continue
            for event in line.events:
                if event.name.startswith(("ThunkExecutor", "while")):  # containers: their body ops are counted
                    continue
                total[event.name] += event.duration_ns
                calls[event.name] += 1
    return [(ns / 1e6 / steps, calls[name] // steps, name) for name, ns in total.most_common(top)]


def matmul_peak_flops(size: int = 2048, repeats: int = 5) -> float:
    import jax
    import jax.numpy as jnp

    a = jax.random.normal(jax.random.key(0), (size, size), jnp.float32)
    f = jax.jit(lambda x: x @ x)
    seconds = _timed(lambda: f(a).block_until_ready(), repeats, f"matmul {size}^3")
    return 2 * size**3 / seconds


def train_flops_per_step(cfg, batch: int, seq: int) -> float:
    """Analytic matmul FLOPs of forward + backward (3x forward) that the model really computes.

    Attention scores and values are counted over the key blocks ``causal_attention`` visits: query block i of n
    sees keys up to its end, so (n + 1) / (2 n) of the full square.
    """
    from motionvla_jax.models.qwen2 import CAUSAL_BLOCK  # after main() has set the thread environment

    d, h, k, dh, m, v = cfg.hidden, cfg.heads, cfg.kv_heads, cfg.head_dim, cfg.mlp, cfg.vocab
    blocks = -(-seq // CAUSAL_BLOCK)
    visited = (blocks + 1) / (2 * blocks) if blocks > 1 else 1.0
    per_token_layer = 2 * (d * h * dh + 2 * d * k * dh + h * dh * d + 3 * d * m) + 4 * seq * h * dh * visited
    forward = batch * seq * (cfg.layers * per_token_layer + 2 * d * v)
    return 3 * forward


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--hidden", type=int, default=512)
    parser.add_argument("--layers", type=int, default=8)
    parser.add_argument("--heads", type=int, default=8)
    parser.add_argument("--kv-heads", type=int, default=2)
    parser.add_argument("--mlp", type=int, default=1536)
    parser.add_argument("--vocab", type=int, default=8192)
    parser.add_argument("--seq", type=int, default=512)
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--prompt", type=int, default=32)
    parser.add_argument("--new-tokens", type=int, default=64)
    parser.add_argument("--profile", default="", help="directory for a jax.profiler trace of the shipped step")
    parser.add_argument(
        "--threads", type=int, default=0,
        help="1: both frameworks single-threaded (steadier on a shared machine); 0: each framework's default",
    )
    args = parser.parse_args(argv)
    if args.threads not in (0, 1):
        parser.error("--threads must be 0 (defaults) or 1")
    # Idle OpenMP workers of torch otherwise busy-wait and take CPU time from the JAX runs that follow
    # (measured: a JAX step 35% slower after one torch matmul on a pinned core); set before torch loads.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    if args.threads == 1:
        # Pin the whole process to one core before jax and torch start their thread pools: XLA sizes its
        # pool from the affinity mask (its thunk executor otherwise runs independent ops on a second
        # core even with single-threaded Eigen), and torch is also set to one thread below.
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})

    import tempfile

    import jax
    import jax.numpy as jnp
    import numpy as np
    import optax
    import torch
    import transformers
    from flax import nnx

    if args.threads == 1:
        torch.set_num_threads(1)

    from motionvla_jax.convert import qwen2 as cq
    from motionvla_jax.models import layers as model_layers
    from motionvla_jax.models.generate import generate
    from motionvla_jax.models.qwen2 import positions_from_valid

    hf_cfg = transformers.Qwen2Config(
        vocab_size=args.vocab, hidden_size=args.hidden, intermediate_size=args.mlp, num_hidden_layers=args.layers,
        num_attention_heads=args.heads, num_key_value_heads=args.kv_heads, tie_word_embeddings=True,
        rope_theta=1e6, attn_implementation="sdpa",
    )
    torch.manual_seed(0)
    hf_model = transformers.Qwen2ForCausalLM(hf_cfg)
    with tempfile.TemporaryDirectory() as tmp:
        hf_model.save_pretrained(tmp)
        cfg, state = cq.import_hf(tmp)
    model = cq.build_model(cfg, state)
    print(f"device: {jax.devices()[0].device_kind} x{jax.device_count()} ; {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.1f}; threads {'1 (pinned to one core)' if args.threads else 'default'}; "
          f"config hidden {cfg.hidden}, layers {cfg.layers}, heads {cfg.heads}/"
          f"{cfg.kv_heads}, mlp {cfg.mlp}, vocab {cfg.vocab}; batch {args.batch} x seq {args.seq}")

    rng = np.random.default_rng(0)
    tokens = rng.integers(0, args.vocab, (args.batch, args.seq + 1)).astype(np.int32)
    inputs, targets = jnp.asarray(tokens[:, :-1]), jnp.asarray(tokens[:, 1:])
    valid = jnp.ones(inputs.shape, bool)

    def loss_fn(m):
        hidden, _ = m(m.embed(inputs), positions_from_valid(valid), valid)
        return optax.softmax_cross_entropy_with_integer_labels(m.logits(hidden), targets).mean()

    def compiled_step(variant_model, *, plain_kernel_grad=False):
        graphdef, params = nnx.split(variant_model)

        def step(params):
            return jax.value_and_grad(lambda p: loss_fn(nnx.merge(graphdef, p)))(params)

        shipped = model_layers.linear_apply
        if plain_kernel_grad:  # trace with XLA's default kernel gradient: Linear as it was before
            model_layers.linear_apply = jnp.dot
        try:
            compiled = jax.jit(step).lower(params).compile()
        finally:
            model_layers.linear_apply = shipped
        def run():
            jax.block_until_ready(compiled(params))

        run.hlo_text = compiled.as_text()
        return run

    unrolled = nnx.merge(*nnx.split(model))
    unrolled.cfg = cfg.replace(scan_layers=False)
    jax_variants = {
        "shipped": compiled_step(model),
        "unrolled": compiled_step(unrolled),
        "plain kernel grad": compiled_step(model, plain_kernel_grad=True),
    }
    run_jax = jax_variants["shipped"]

    t_ids, t_targets = torch.from_numpy(tokens[:, :-1].astype(np.int64)), torch.from_numpy(tokens[:, 1:].astype(np.int64))
    hf_model.train()

    def run_torch():
        hf_model.zero_grad(set_to_none=True)
        logits = hf_model(input_ids=t_ids).logits
        loss = torch.nn.functional.cross_entropy(logits.reshape(-1, args.vocab).float(), t_targets.reshape(-1))
        loss.backward()

    print("[1/3] matmul peak", file=sys.stderr)
    peak = matmul_peak_flops()
    print("[2/3] forward+backward", file=sys.stderr)
    if args.threads == 0:
        torch_s, torch_threads = _timed_torch_best(run_torch, args.repeats, "torch train step", True)
        jax_times = _timed_interleaved(jax_variants, args.repeats, "jax train step")
    else:  # one thread each: torch interleaved with the JAX forms, so load changes hit all alike
        jax_times = _timed_interleaved({**jax_variants, "torch": run_torch}, args.repeats, "train step")
        torch_s, torch_threads = jax_times.pop("torch"), 1
    jax_s = jax_times["shipped"]
    n_tokens = args.batch * args.seq
    flops = train_flops_per_step(cfg, args.batch, args.seq)
    print(f"train step  jax {n_tokens / jax_s:10.1f} tok/s | torch {n_tokens / torch_s:10.1f} tok/s "
          f"({torch_threads} threads) | ratio {torch_s / jax_s:.2f}x (goal >= 1.0x)")
    for name, seconds in jax_times.items():
        print(f"  jax {name:18s} {seconds:7.3f} s/step = {n_tokens / seconds:8.1f} tok/s, "
              f"{torch_s / seconds:.2f}x torch, {jax_s / seconds:.2f}x shipped")
    if args.profile:
        steps = 2
        with jax.profiler.trace(args.profile):
            for _ in range(steps):
                run_jax()
        print(f"top XLA ops of the shipped step (ms per step, calls per step), trace in {args.profile}:")
        for ms, calls, name in top_xla_ops(args.profile, steps):
            print(f"  {ms:9.2f} ms  x{calls:<4d} {name:28s} {describe_op(run_jax.hlo_text, name)}")
    print(f"train FLOP/s jax {flops / jax_s / 1e9:.1f} GFLOP/s of matmul peak {peak / 1e9:.1f} GFLOP/s = "
          f"{100 * flops / jax_s / peak:.1f}% (goal >= 50%); torch {100 * flops / torch_s / peak:.1f}%")

    print("[3/3] greedy decode", file=sys.stderr)
    hf_model.eval()
    prompt = tokens[:1, : args.prompt]
    p_embeds, p_valid = model.embed(jnp.asarray(prompt)), jnp.ones(prompt.shape, bool)
    new = args.new_tokens

    def run_jax_decode():
        return generate(model, p_embeds, p_valid, max_new_tokens=new).tokens.block_until_ready()

    t_prompt = torch.from_numpy(prompt.astype(np.int64))

    def run_hf_decode():
        with torch.no_grad():
            return hf_model.generate(t_prompt, attention_mask=torch.ones_like(t_prompt), max_new_tokens=new,
                                     min_new_tokens=new, do_sample=False, eos_token_id=None, pad_token_id=0)

    jax_d = _timed(run_jax_decode, args.repeats, "jax decode")
    hf_d, hf_threads = _timed_torch_best(run_hf_decode, args.repeats, "hf decode", args.threads == 0)
    torch.set_num_threads(hf_threads)
    same = np.asarray(run_jax_decode())[0].tolist() == run_hf_decode()[0, args.prompt :].tolist()
    print(f"decode      jax {new / jax_d:10.1f} tok/s | hf generate {new / hf_d:10.1f} tok/s ({hf_threads} threads) | "
          f"ratio {hf_d / jax_d:.2f}x (goal >= 2x); prompt {args.prompt}, {new} new tokens, same tokens: {same}")
    print(f"load average at the end {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
