"""PNG plots of labelled teleop episodes of the physical benchmark's held-back split: the annotator's truth, the
adaptive labeler on the realized path (states), on the commands (actions), and the per-source tuned fixed baseline.

    .venv/bin/python benchmarks/motion_physical/plots.py [--out docs/img] [--seconds 12]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench  # noqa: E402
from motionvla_jax.motion import default_config  # noqa: E402
from motionvla_jax.motion.plot import plot_episode  # noqa: E402

EPISODES = (("phone", 0), ("keyboard", 1), ("contact", 2), ("human", 0))


def shrink(path: Path, scale: float = 0.7, colours: int = 48) -> Path:
    """Small enough to commit: downscaled and saved with a palette of a few dozen colours."""
    from PIL import Image

    with Image.open(path) as image:
        small = image.convert("RGB").resize((int(image.width * scale), int(image.height * scale)), Image.LANCZOS)
    small.quantize(colors=colours, method=Image.Quantize.MEDIANCUT).save(path, optimize=True)
    return path


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="docs/img")
    parser.add_argument("--seconds", type=float, default=12.0, help="plot the first N seconds of each episode")
    args = parser.parse_args(argv)
    sources = bench.load("test")
    for name, ep in EPISODES:
        src = sources[name]
        n = int(args.seconds * src.fps)
        states = bench.label_adaptive(src, "states", default_config("states", euler=src.eef_euler is not None))[ep][:n]
        actions = bench.label_adaptive(src, "actions", default_config("actions"))[ep][:n]
        rel, _ = bench.tuned_fixed(src, "states")
        fixed = bench.label_fixed(src, "states", rel * bench.threshold_unit(src, "states"))[ep][:n]
        truth = src.truth[ep][:n]
        path = src.signal("states")[ep][:n]  # its cumulative sum is the realized path
        panels = [("truth (reference annotator, realized path)", truth), ("adaptive, --signal states", states),
                  ("adaptive, --signal actions", actions), (f"fixed, θ tuned for the source ({rel:.2g})", fixed)]
        short = ("adaptive states", "adaptive actions", "fixed")
        score = {k: float(np.all(c == truth, axis=1).mean()) for k, (_, c) in zip(short, panels[1:])}
        title = f"{name}, test episode {ep}: exact " + ", ".join(f"{k} {v:.0%}" for k, v in score.items())
        out = shrink(plot_episode(path, src.fps, panels, Path(args.out) / f"motion_physical_{name}.png", title))
        print(f"wrote {out} ({out.stat().st_size / 1e3:.0f} kB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
