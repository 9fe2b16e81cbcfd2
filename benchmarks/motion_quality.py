"""Quality of the adaptive labeler against the ECoT-style fixed baseline: on the physical benchmark (default) and on
the kinematic synthetic generator (--synthetic).

Physical (benchmarks/motion_physical/: robosuite OSC_POSE teleop sources at 20 Hz and Meta-World experts at 10 Hz,
ground truth from the realized path by the benchmark's own annotator): per source and pooled, both input signals
(actions, states), both methods, the fixed baseline's θ tuned per source on the scored split itself; --ablations
scores the adaptive labeler with one mechanism changed at a time. The defaults were chosen on split "tune";
the report is on the held-back split "test".

    .venv/bin/python benchmarks/motion_quality.py [--split test] [--ablations] [--signals actions,states]
    .venv/bin/python benchmarks/motion_quality.py --synthetic [--seed 1] [--episodes 16] [--ablations]

Synthetic:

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
from pathlib import Path

import numpy as np

from motionvla_jax.motion import AdaptiveConfig, FixedConfig, action_stats, default_config, label_batch
from motionvla_jax.motion.segments import false_segments, step_accuracy
from motionvla_jax.motion.synthetic import SYNTHETIC_TUNED, Condition, make_dataset, pad_episodes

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


def physical_ablations(config: AdaptiveConfig) -> dict[str, AdaptiveConfig]:
    """One mechanism changed at a time (the paper's first, then this project's extensions)."""
    one = config.mid_s
    return {
        "eq. 1 adaptive term on: beta = 0.1 s": replace(config, beta=0.1),
        "eq. 1 adaptive term on: beta = 0.3 s": replace(config, beta=0.3),
        "one window for fast, mid and slow (= mid_s)": replace(config, fast_s=one, mid_s=one, slow_s=one),
        "no distinct fast window (fast_s = mid_s)": replace(config, fast_s=config.mid_s),
        "no distinct slow window (slow_s = mid_s)": replace(config, slow_s=config.mid_s),
        "T_base of eq. 1 = 0.02 (per-axis floors)": replace(config, axis_thresholds=(0.02,) * 6),
        "lower gates (move and angle T x 2/3)": replace(config, move_threshold=config.move_threshold * 2 / 3,
                                                        angle_threshold=config.angle_threshold * 2 / 3),
        "higher gates (move and angle T x 4/3)": replace(config, move_threshold=config.move_threshold * 4 / 3,
                                                         angle_threshold=config.angle_threshold * 4 / 3),
        "per-dimension normalization (scale)": replace(config, normalization="scale"),
        "literal affine normalization": replace(config, normalization="affine"),
        "no majority vote (smooth_s = 0)": replace(config, smooth_s=0.0),
        "extend = False": replace(config, extend=False),
        "backward windows": replace(config, direction="backward"),
        "no command-gap tolerance (gap_s = 0)": replace(config, gap_s=0.0),
        "no controller-lag delay (delay_s = 0)": replace(config, delay_s=0.0),
        "gripper look-ahead only (0.45 s, no behind)": replace(config, gripper_s=0.45, gripper_behind_s=0.0),
        "last step not continued": replace(config, continue_last=False),
        "no speed floors (move_floor = angle_floor = None)": replace(config, move_floor=None, angle_floor=None),
        "no drift window (drift_s = 0)": replace(config, drift_s=0.0),
        "drift window on (drift_s = 1 s)": replace(config, drift_s=1.0),
        "drift window not steady (drift_steady = 0)": replace(config, drift_steady=0.0),
        "drift window not straight (drift_straight = 0)": replace(config, drift_straight=0.0),
        "the action defaults (AdaptiveConfig())": AdaptiveConfig(),
        "no minimum segment (min_segment_s = 0)": replace(config, min_segment_s=0.0),
        "longer minimum segment (min_segment_s = 0.3 s)": replace(config, min_segment_s=0.3),
        "stroke words from the net motion (stroke_words)": replace(config, stroke_words=True),
        "rotation by this config (rotation_config = None)": replace(config, rotation_config=None),
    }


SIGNAL_NAMES = {"actions": "actions", "states": "path (orientation from the path)",
                "states-no-euler": "path (no orientation given, rotation from actions)"}


def table(pooled: dict, signals, method: str = "adaptive") -> str:
    """The issue's layout: one row per source group and signal; adaptive labeler with each signal's defaults."""
    import bench  # noqa: E402  (benchmarks/motion_physical/bench.py, on the path once physical() ran)

    lines = ["| source, signal | exact | translation words right | tilt right | rotate right | non-stop steps exact "
             "| segments / true |", "|---|---|---|---|---|---|---|"]
    for group, names in bench.GROUPS:
        for sig in signals:
            accs = [a for n in names for a in pooled.get((sig, method, n), [])]
            if not accs:
                continue
            r = bench.rates(bench.pool(accs))
            lines.append(f"| {group}, {SIGNAL_NAMES.get(sig, sig)} | {r['exact']:.1%} | {r['move']:.1%} | "
                         f"{r['tilt']:.1%} | {r['rotate']:.1%} | {r['nonstop']:.1%} | {r['overseg']:.2f} |")
    return "\n".join(lines)


def physical(args) -> int:
    sys.path.insert(0, str(Path(__file__).resolve().parent / "motion_physical"))
    import bench  # noqa: E402  (benchmarks/motion_physical/bench.py)

    if not Path(args.data).is_file():
        print(f"{args.data}: missing; run benchmarks/motion_physical/generate.py first", file=sys.stderr)
        return 2
    sources = bench.load(args.split, Path(args.data))
    signals = args.signals.split(",")
    # Each signal has its defaults (motion.default_config): the state preset has physical speed floors.
    configs = {(sig, name): bench.default_for(sig, src) for sig in signals for name, src in sources.items()}
    variants = {key: physical_ablations(cfg) for key, cfg in configs.items()} if args.ablations else {}
    names = tuple(next(iter(variants.values()))) if variants else ()
    cols = ("exact", "move", "tilt", "rotate", "gripper", "tol", "nonstop", "overseg")
    print(f"physical benchmark, split {args.split!r}: " + ", ".join(
        f"{n} {sum(len(t) for t in s.truth)} steps at {s.fps:g} Hz" for n, s in sources.items()))
    print(f"{'signal':<8} {'source':<11} {'method':<9} " + " ".join(f"{c:>7}" for c in cols) + "   θ rel")
    pooled: dict = {}
    start = time.perf_counter()
    for sig in signals:
        for name, src in sources.items():
            adaptive = bench.scores(bench.label_adaptive(src, sig, configs[(sig, name)]), src.truth, src.fps)
            rel, fixed = bench.tuned_fixed(src, sig)
            for method, acc, extra in (("adaptive", adaptive, ""), ("fixed", fixed, f"   {rel:.3g}")):
                r = bench.rates(acc)
                print(f"{sig:<8} {name:<11} {method:<9} " + " ".join(
                    f"{r[c]:>7.3f}" if c == "overseg" else f"{r[c]:>7.1%}" for c in cols) + extra)
                pooled.setdefault((sig, method, name in bench.TELEOP), []).append(acc)
                pooled.setdefault((sig, method, name), []).append(acc)
            for vname, cfg in variants.get((sig, name), {}).items():
                acc = bench.scores(bench.label_adaptive(src, sig, cfg), src.truth, src.fps)
                pooled.setdefault((sig, vname, name in bench.TELEOP), []).append(acc)
        print(f"  [{sig} done, {time.perf_counter() - start:.0f}s]", file=sys.stderr, flush=True)
    print()
    print(table(pooled, signals))
    print()
    for sig in signals:
        for label_, keep in (("teleop", (True,)), ("all", (True, False))):
            row = {}
            for method in ("adaptive", "fixed"):
                row[method] = bench.rates(bench.pool(a for t in keep for a in pooled.get((sig, method, t), [])))
            a, f = row["adaptive"], row["fixed"]
            print(f"{sig:<8} {label_:<7} adaptive exact {a['exact']:6.1%} non-stop {a['nonstop']:6.1%} "
                  f"±0.1 s {a['tol']:6.1%} over-seg {a['overseg']:.2f} | fixed tuned per source exact "
                  f"{f['exact']:6.1%} non-stop {f['nonstop']:6.1%} over-seg {f['overseg']:.2f} | "
                  f"difference {100 * (a['exact'] - f['exact']):+.1f} points")
    if "actions" in signals:
        counts = {name: bench.command_mismatch(src) for name, src in sources.items() if name in bench.TELEOP}
        total = [sum(c[i] for c in counts.values()) for i in (0, 1)]
        print("teleop steps whose truth the commands of t-1 .. t+4 contradict (a rough count of what a labeler "
              "reading the commands cannot see): " + ", ".join(f"{n} {b / s:.1%}" for n, (s, b) in counts.items())
              + f", pooled {total[1] / total[0]:.1%}")
    if variants:
        print()
        print(f"{'ablation (adaptive, exact match)':<48} " + " ".join(f"{s + ' teleop':>15} {s + ' all':>12}"
                                                                       for s in signals))
        for vname in ("adaptive (defaults)",) + names:
            key = "adaptive" if vname == "adaptive (defaults)" else vname
            cells = []
            for sig in signals:
                tele = bench.rates(bench.pool(pooled[(sig, key, True)]))
                every = bench.rates(bench.pool(pooled[(sig, key, True)] + pooled.get((sig, key, False), [])))
                cells.append(f"{tele['exact']:>15.1%} {every['exact']:>12.1%}")
            print(f"{vname:<48} " + " ".join(cells))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--synthetic", action="store_true", help="the kinematic synthetic generator instead")
    parser.add_argument("--split", default="test", help="physical split: test (held back, default) or tune")
    parser.add_argument("--signals", default="actions,states,states-no-euler",
                        help="physical: input signals to score (actions, states, states-no-euler)")
    parser.add_argument("--data", default=str(Path(__file__).resolve().parent / "motion_physical" /
                                              "trajectories.npz"), help="physical benchmark file")
    parser.add_argument("--seed", type=int, default=1, help="synthetic data seed (defaults were chosen on seed 0)")
    parser.add_argument("--episodes", type=int, default=16, help="synthetic episodes per condition")
    parser.add_argument("--ablations", action="store_true", help="also score variants of the adaptive labeler")
    args = parser.parse_args(argv)
    if not args.synthetic:
        return physical(args)
    config = SYNTHETIC_TUNED  # this generator's truth is the command itself (see motion/synthetic.py)
    variants = {name: replace(config, **change) for name, change in ABLATIONS.items()} if args.ablations else {}
    variants["the physical benchmark's defaults (AdaptiveConfig())"] = AdaptiveConfig()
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
