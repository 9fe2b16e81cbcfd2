"""Quality of the adaptive labeler against the ECoT-style fixed baseline on synthetic episodes with known truth.

Each condition is one synthetic "dataset" (motionvla_jax/motion/synthetic.py): an action scale, a control rate,
a jitter level and a mix of fast/slow moves. The adaptive labeler runs with its defaults and statistics computed
from the condition's own data. The baseline's threshold is tuned per condition by grid search on that very
condition (its best accuracy there), as the paper tuned ECoT per dataset. Prints step accuracy and the
false-segment rate of both, per condition, then overall and on the jittery conditions.

    .venv/bin/python benchmarks/motion_quality.py [--seed 1] [--episodes 16] [--ablations]

--ablations also prints the adaptive labeler's accuracy with one design choice changed at a time.
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from dataclasses import replace

import numpy as np

from motionvla_jax.motion import AdaptiveConfig, FixedConfig, action_stats, label_batch
from motionvla_jax.motion.segments import false_segments, step_accuracy
from motionvla_jax.motion.synthetic import Condition, make_dataset, pad_episodes

ABLATIONS = {
    "smooth_s = 0 (no majority vote)": {"smooth_s": 0.0},
    "beta = 0 (no eq. 1 speed term)": {"beta": 0.0},
    "extend = False (a window labels only its own step)": {"extend": False},
    "backward windows": {"direction": "backward"},
    "literal affine normalization": {"normalization": "affine"},
}

FPS = (3.0, 5.0, 10.0, 20.0, 30.0)
SCALES = (1e-3, 1.0, 1e2)
# (jitter, noise): clean; speed-proportional jitter of 25% and 50% over a 2% sensor-noise floor.
NOISE = ((0.0, 0.0), (0.25, 0.02), (0.5, 0.02))
SPEEDS = ("fast", "mixed")
# Baseline thresholds tried per condition: 49 values over 4 decades around the condition's per-step motion.
GRID = np.logspace(-3, 1, 49)
# ECoT compares the gripper change with θ; with θ tuned to the pose scale that would break the 0/1 gripper, so
# the baseline gets a fixed, sensible gripper threshold instead (in its favour).
BASELINE_GRIPPER = 0.5


def conditions(episodes: int) -> list[Condition]:
    out = []
    for fps, scale, (jitter, noise), speeds in itertools.product(FPS, SCALES, NOISE, SPEEDS):
        name = f"fps={fps:g} scale={scale:g} jitter={jitter:g} {speeds}"
        out.append(Condition(name, fps=fps, scale=scale, jitter=jitter, noise=noise, speeds=speeds,
                             num_episodes=episodes))
    return out


def score(pred: np.ndarray, true: np.ndarray, lengths: np.ndarray) -> tuple[float, float]:
    """(step accuracy, false-segment rate) over a padded batch."""
    false = total = 0
    for b, n in enumerate(lengths):
        f, t = false_segments(pred[b, :n], true[b, :n])
        false, total = false + f, total + t
    return step_accuracy(pred, true, lengths), false / max(total, 1)


def evaluate(cond: Condition, seed: int, config: AdaptiveConfig, variants: dict[str, AdaptiveConfig]) -> dict:
    actions, true, lengths = pad_episodes(make_dataset(cond, seed))
    q01, q99 = action_stats(np.concatenate([a[:n] for a, n in zip(actions, lengths)]))
    adaptive = score(label_batch(actions, lengths, cond.fps, q01, q99, config=config), true, lengths)
    ablations = {name: score(label_batch(actions, lengths, cond.fps, q01, q99, config=cfg), true, lengths)
                 for name, cfg in variants.items()}
    # Per-step translation of the condition: the grid is relative to it, so every scale gets the same grid.
    unit = cond.speed * cond.scale / cond.fps
    best = (-1.0, 1.0, 0.0)
    for theta in GRID * unit:
        fixed_cfg = FixedConfig(threshold=float(theta), gripper_threshold=BASELINE_GRIPPER)
        acc, fsr = score(label_batch(actions, lengths, cond.fps, method="fixed", config=fixed_cfg), true, lengths)
        if acc > best[0]:
            best = (acc, fsr, float(theta / unit))
    return {"adaptive": adaptive, "fixed": best[:2], "theta": best[2], "steps": int(lengths.sum()),
            "ablations": ablations}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=1, help="data seed (the defaults were chosen on seed 0)")
    parser.add_argument("--episodes", type=int, default=16, help="episodes per condition")
    parser.add_argument("--ablations", action="store_true", help="also score variants of the adaptive labeler")
    args = parser.parse_args(argv)
    config = AdaptiveConfig()
    variants = {name: replace(config, **change) for name, change in ABLATIONS.items()} if args.ablations else {}
    conds = conditions(args.episodes)
    rows, start = [], time.perf_counter()
    print(f"{'condition':<40} {'adaptive acc':>12} {'false seg':>9} {'fixed acc':>10} {'false seg':>9} "
          f"{'θ/step':>7}")
    for i, cond in enumerate(conds):
        r = evaluate(cond, args.seed + 1000 * i, config, variants)
        rows.append((cond, r))
        print(f"{cond.name:<40} {r['adaptive'][0]:>12.1%} {r['adaptive'][1]:>9.1%} {r['fixed'][0]:>10.1%} "
              f"{r['fixed'][1]:>9.1%} {r['theta']:>7.3g}", flush=True)
        elapsed = time.perf_counter() - start
        print(f"  [{i + 1}/{len(conds)}, {elapsed:.0f}s, ETA {elapsed / (i + 1) * (len(conds) - i - 1):.0f}s]",
              file=sys.stderr, flush=True)

    def mean(pick, keep=lambda c: True) -> float:
        vals = [(pick(r), r["steps"]) for c, r in rows if keep(c)]
        return sum(v * n for v, n in vals) / sum(n for _, n in vals)

    print()
    for title, keep in (("overall", lambda c: True), ("jittery (jitter > 0)", lambda c: c.jitter > 0),
                        ("clean (jitter = 0)", lambda c: c.jitter == 0)):
        a, f = mean(lambda r: r["adaptive"][0], keep), mean(lambda r: r["fixed"][0], keep)
        af, ff = mean(lambda r: r["adaptive"][1], keep), mean(lambda r: r["fixed"][1], keep)
        print(f"{title:<22} adaptive {a:6.1%} (false seg {af:5.1%})   fixed, tuned per condition {f:6.1%} "
              f"(false seg {ff:5.1%})   difference {100 * (a - f):+.1f} points")
    for name in variants:
        acc = {title: mean(lambda r: r["ablations"][name][0], keep) for title, keep in
               (("overall", lambda c: True), ("jittery", lambda c: c.jitter > 0), ("clean", lambda c: c.jitter == 0))}
        print(f"ablation: {name:<52} " + "   ".join(f"{k} {v:6.1%}" for k, v in acc.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
