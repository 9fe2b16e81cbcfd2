"""Choose the adaptive labeler's defaults on the physical benchmark's *tune* split only.

A random search around a start point, then one-field-at-a-time local searches, scoring both input signals.
The held-back *test* split is never read here.

Objective: mean exact match over the sources (teleop weighted 4:1 against Meta-World, both signals), minus a
penalty of 0.2 per unit of over-segmentation outside 0.8-1.3.

    .venv/bin/python benchmarks/motion_physical/tune.py [--trials 300] [--rounds 2]
    .venv/bin/python benchmarks/motion_physical/tune.py --signals states --from-defaults --floors --trials 400
        (the state preset, motion.STATE_CONFIG: the speed floors are searched too; state input only)
    .venv/bin/python benchmarks/motion_physical/tune.py --signals states --from-defaults --floors --drift
        (also the drift window: drift_s, drift_share, drift_straight, drift_steady)
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench  # noqa: E402
from motionvla_jax.motion import AdaptiveConfig, default_config  # noqa: E402

SPACE = {  # field: (low, high, log-scale)
    "fast_s": (0.1, 0.5, False), "mid_s": (0.1, 0.8, False), "slow_s": (0.3, 2.0, False),
    "tau_s": (0.2, 2.0, False), "move_threshold": (0.02, 0.4, True), "angle_threshold": (0.02, 0.8, True),
    "xyz_base": (0.001, 0.2, True), "angle_base": (0.001, 0.4, True), "beta": (0.0, 1.5, False),
    "axis_share": (0.2, 0.6, False), "smooth_s": (0.0, 0.6, False), "gap_s": (0.0, 0.3, False),
    "delay_s": (0.0, 0.2, False), "min_segment_s": (0.0, 0.6, False),
}


START = dict(fast_s=0.12, mid_s=0.37, slow_s=0.45, tau_s=0.65, move_threshold=0.155, angle_threshold=0.124,
             xyz_base=0.02, angle_base=0.02, beta=0.1, axis_share=0.27, smooth_s=0.21, gap_s=0.1, delay_s=0.05,
             min_segment_s=0.0)


def make(values: dict) -> AdaptiveConfig | None:
    v = dict(values)
    xyz, ang = v.pop("xyz_base"), v.pop("angle_base")
    f, m, s = sorted((v.pop("fast_s"), v.pop("mid_s"), v.pop("slow_s")))
    try:
        return AdaptiveConfig(fast_s=f, mid_s=m, slow_s=s, axis_thresholds=(xyz,) * 3 + (ang,) * 3,
                              gripper_s=0.1, gripper_behind_s=0.2, normalization="group", **v)
    except ValueError:
        return None


def values_of(cfg: AdaptiveConfig) -> dict:
    out = {k: getattr(cfg, k) or 0.0 for k in SPACE if hasattr(cfg, k)}
    out["xyz_base"], out["angle_base"] = cfg.axis_thresholds[0], cfg.axis_thresholds[3]
    return out


def objective(sources: dict, cfg: AdaptiveConfig, signals=("actions", "states")) -> tuple[float, dict]:
    total, weight, detail = 0.0, 0.0, {}
    for sig in signals:
        for name, src in sources.items():
            r = bench.rates(bench.scores(bench.label_adaptive(src, sig, cfg), src.truth, src.fps))
            w = 4.0 if name in bench.TELEOP else 1.0
            over = max(0.0, 0.8 - r["overseg"], r["overseg"] - 1.3)
            total += w * (r["exact"] - 0.2 * over)
            weight += w
            detail[(sig, name)] = r
    return total / weight, detail


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=300)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--signals", default="actions,states")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--data", default=str(bench.DATA))
    parser.add_argument("--from-defaults", action="store_true",
                        help="start from the signal's defaults (default_config; AdaptiveConfig() for both signals) "
                             "instead of the original start point")
    parser.add_argument("--floors", action="store_true",
                        help="also search the physical speed floors (state input only: run with --signals states)")
    parser.add_argument("--drift", action="store_true", help="also search the drift window's fields")

    args = parser.parse_args(argv)

    from tqdm import tqdm

    signals = tuple(args.signals.split(","))
    sources = bench.load("tune", Path(args.data))
    rng = np.random.default_rng(args.seed)
    if args.from_defaults:
        best_cfg = default_config(signals[0]) if len(signals) == 1 else AdaptiveConfig()
    else:
        best_cfg = make(START)
    if args.drift:
        SPACE.update(drift_s=(0.0, 2.0, False), drift_share=(0.1, 1.5, True), drift_straight=(0.0, 1.0, False),
                     drift_steady=(0.0, 1.0, False))
        if not best_cfg.drift_s:
            best_cfg = dataclasses.replace(best_cfg, drift_s=1.0)
    if args.floors:
        SPACE.update(move_floor=(0.0, 0.2, False), angle_floor=(0.0, 1.0, False))
        best_cfg = dataclasses.replace(best_cfg, move_floor=best_cfg.move_floor or 0.05,
                                       angle_floor=best_cfg.angle_floor or 0.3)
    best, _ = objective(sources, best_cfg, signals)
    for _ in tqdm(range(args.trials), desc="random search around the start"):
        vals = {k: v * float(np.exp(rng.normal(0, 0.35))) if v else float(rng.uniform(0, 0.1))
                for k, v in values_of(best_cfg).items()}
        for k, (lo, hi, _) in SPACE.items():
            vals[k] = float(np.clip(vals[k], lo, hi))
        cfg = make(vals)
        if cfg is None:
            continue
        score, _ = objective(sources, cfg, signals)
        if score > best:
            best, best_cfg = score, cfg
            tqdm.write(f"{score:.4f} {vals}")
    for _ in range(args.rounds):
        for k in tqdm(SPACE, desc="local search"):
            for factor in (0.0, 0.6, 0.8, 1.25, 1.6):
                vals = values_of(best_cfg)
                vals[k] = vals[k] * factor if vals[k] else 0.05
                if factor == 0.0 and k not in ("beta", "gap_s", "delay_s", "smooth_s", "xyz_base", "angle_base",
                                                "drift_s", "drift_straight", "drift_steady", "min_segment_s"):
                    continue
                cfg = make(vals)
                if cfg is None:
                    continue
                score, _ = objective(sources, cfg, signals)
                if score > best:
                    best, best_cfg = score, cfg
    print(f"best objective {best:.4f}")
    print(best_cfg)
    _, detail = objective(sources, best_cfg, signals)
    for (sig, name), r in detail.items():
        print(f"{sig:8s} {name:11s} " + " ".join(f"{k} {v:.3f}" for k, v in r.items()))
    print({k: (round(v, 4) if isinstance(v, float) else v) for k, v in dataclasses.asdict(best_cfg).items()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
