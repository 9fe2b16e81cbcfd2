"""Steps per second of both labelers, vectorized against their plain per-step references, on one core.

    .venv/bin/python benchmarks/motion_speed.py [--episodes 512] [--steps 400] [--repeats 5]

Pins the process to one CPU and one BLAS/OpenMP thread before numpy loads, so the numbers are single-core.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"
if hasattr(os, "sched_setaffinity"):
    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from motionvla_jax.motion import (STATE_CONFIG, AdaptiveConfig, FixedConfig, action_stats,  # noqa: E402
                                  default_config, label_batch)
from motionvla_jax.motion.reference import adaptive_reference, fixed_reference  # noqa: E402
from motionvla_jax.motion.synthetic import Condition, make_dataset, pad_episodes  # noqa: E402


def best_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=512, help="episodes in the vectorized batch")
    parser.add_argument("--steps", type=int, default=400, help="steps per episode (padded batch width)")
    parser.add_argument("--reference-episodes", type=int, default=2, help="episodes the per-step reference labels")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--fps", type=float, default=20.0)
    args = parser.parse_args(argv)

    cond = Condition("speed", fps=args.fps, jitter=0.25, noise=0.02, num_episodes=args.episodes,
                     segments=(40, 40))
    actions, _, lengths = pad_episodes(make_dataset(cond, seed=0))
    actions, lengths = actions[:, :args.steps], np.minimum(lengths, args.steps)
    q01, q99 = action_stats(actions.reshape(-1, 7))
    steps = int(lengths.sum())
    ref_eps = [actions[i, :lengths[i]] for i in range(args.reference_episodes)]
    ref_steps = sum(len(e) for e in ref_eps)
    print(f"batch {actions.shape[0]} x {actions.shape[1]} ({steps} steps) at {args.fps:g} Hz; reference on "
          f"{ref_steps} steps; one core, best of {args.repeats}")
    # How fast this core is right now: shared machines vary several-fold with the load of other jobs.
    a, b = np.ones((6, 8192), np.float32), np.ones((6, 8192), np.float32)
    add = best_time(lambda: [np.add(a, b, out=a) for _ in range(100)], args.repeats) / 100
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; one float32 add over a cache-resident "
          f"[6, 8192] takes {add * 1e6:.1f} us ({add / a.size * 1e9:.2f} ns per value)")
    adaptive, fixed, no_euler = AdaptiveConfig(), FixedConfig(), default_config("states", euler=False)
    rows = [
        ("adaptive", lambda: label_batch(actions, lengths, args.fps, q01, q99, config=adaptive),
         lambda: [adaptive_reference(e, args.fps, q01, q99, adaptive) for e in ref_eps]),
        # The state preset (speed floors and the drift window) on the same rows: its numbers are not a path in
        # metres, but every mechanism runs, which is what the timing is about.
        ("states", lambda: label_batch(actions, lengths, args.fps, q01, q99, config=STATE_CONFIG),
         lambda: [adaptive_reference(e, args.fps, q01, q99, STATE_CONFIG) for e in ref_eps]),
        # A path without orientation: the position by the state preset, tilt and rotate by the action defaults
        # (`rotation_config`), so two labelling passes.
        ("no-euler", lambda: label_batch(actions, lengths, args.fps, q01, q99, config=no_euler),
         lambda: [adaptive_reference(e, args.fps, q01, q99, no_euler) for e in ref_eps]),
        ("fixed", lambda: label_batch(actions, lengths, args.fps, method="fixed", config=fixed),
         lambda: [fixed_reference(e, fixed) for e in ref_eps]),
    ]
    for name, vectorized, reference in rows:
        fast = steps / best_time(vectorized, args.repeats)
        slow = ref_steps / best_time(reference, 2)  # best of two, like the vectorized side (the first warms up)
        print(f"{name:<9} vectorized {fast / 1e6:8.2f} M steps/s   per-step reference {slow / 1e3:8.1f} k steps/s"
              f"   ratio {fast / slow:8.0f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
