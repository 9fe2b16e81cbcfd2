"""`motionvla plot metrics WORKDIR [WORKDIR ...] --out curves.png`: the training curves of one or more runs.

Panels: loss, motion and action token accuracy, de-normalized action L1, learning rate and gradient norm, and
throughput; held-out evaluation rows are drawn as markers on the same axes. Several workdirs overlay (e.g. the
with- and without-motion arms).
"""

from __future__ import annotations

import argparse
from pathlib import Path

PANELS = (("loss", "token loss"), ("motion_accuracy", "motion accuracy"), ("action_accuracy", "action accuracy"),
          ("action_l1", "action L1 (dataset units)"), ("lr", "learning rate"), ("grad_norm", "grad norm"),
          ("tokens_per_s", "tokens / s"), ("data_wait_share", "data-wait share"))


def register(groups) -> None:
    p = groups.add_parser("plot", help="plot training curves")
    sub = p.add_subparsers(dest="plot_command", required=True)
    m = sub.add_parser("metrics", help="loss/accuracy/L1/lr curves of training workdirs, as a PNG")
    m.add_argument("workdirs", nargs="+", help="training workdirs (each holds metrics.jsonl)")
    m.add_argument("--out", required=True, help="output PNG path (a directory gets curves.png inside)")
    m.add_argument("--smooth", type=int, default=1, help="moving-average window in logged rows (default 1: none)")
    m.set_defaults(func=run)


def plot_metrics(workdirs: list[str], out: str | Path, *, smooth: int = 1) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from motionvla_jax.atomic import atomic_path
    from motionvla_jax.train.metrics import latest_rows, read_metrics

    out = Path(out)
    if out.is_dir():
        out = out / "curves.png"
    if smooth < 1:
        raise ValueError(f"--smooth must be >= 1, got {smooth}")
    runs = []
    for workdir in workdirs:
        rows = read_metrics(workdir)
        runs.append((Path(workdir).name, latest_rows(rows), latest_rows(rows, eval_rows=True)))
    fig, axes = plt.subplots(2, 4, figsize=(16, 7))
    for ax, (key, title) in zip(axes.flat, PANELS):
        for label, train_rows, eval_rows in runs:
            pts = [(r["step"], r[key]) for r in train_rows if isinstance(r.get(key), (int, float))]
            if pts:
                steps, values = np.array(pts, dtype=float).T
                if smooth > 1 and len(values) >= smooth:
                    values = np.convolve(values, np.ones(smooth) / smooth, mode="valid")
                    steps = steps[smooth - 1:]
                ax.plot(steps, values, label=label)
            ev = [(r["step"], r[f"eval/{key}"]) for r in eval_rows if isinstance(r.get(f"eval/{key}"), (int, float))]
            if ev:
                ax.plot(*np.array(ev, dtype=float).T, "o--", label=f"{label} (held out)")
        ax.set_title(title)
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    axes.flat[0].legend(fontsize=8)
    fig.suptitle("training curves: " + ", ".join(label for label, _, _ in runs))
    fig.tight_layout()
    with atomic_path(out, ".png") as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    return out


def run(args: argparse.Namespace) -> int:
    path = plot_metrics(args.workdirs, args.out, smooth=args.smooth)
    print(f"wrote {path}")
    return 0
