"""One episode's path, rotation and gripper over time, with its labelled segments coloured and named: the
adaptive labels above, the fixed baseline's below.

Each panel has two rows on a shared time axis: the xyz path (cumulative actions) with the gripper command, and
the cumulative roll/pitch/yaw, so the tilt and rotate words can be checked against the rotation they name. The
colour of a segment is a fixed function of its label (red/green/blue channels for x/y/z words, a hatch for
tilt/rotate/gripper words), so the same label looks the same in every episode and every plot. Labels look
ahead: a segment starts where the motion it names starts inside the window, i.e. slightly before the path
visibly bends; the figure says so.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from motionvla_jax.motion.segments import segment_bounds
from motionvla_jax.motion.text import codes_to_texts, text_to_code

LOOK_AHEAD_NOTE = ("labels look ahead: each step names the motion its action starts (windows t .. t+w-1), so a "
                   "segment begins slightly before the path visibly changes")


def label_style(text: str) -> tuple[tuple[float, float, float], str]:
    """(RGB colour, hatch) of a label, the same in every plot: x/y/z words set the red/green/blue channels,
    tilt/rotate/gripper words a hatch pattern; "stop" is white."""
    if text == "stop":
        return (1.0, 1.0, 1.0), ""
    code = text_to_code(text)
    rgb = tuple(float(0.5 + 0.4 * c) for c in code[:3])
    hatch = ""
    hatch += {1: "//", -1: "\\\\"}.get(int(code[3]), "")  # tilt up / down
    hatch += {1: "oo", -1: ".."}.get(int(code[4]), "")  # rotate ccw / cw
    hatch += {1: "++", -1: "xx"}.get(int(code[5]), "")  # open / close gripper
    return rgb, hatch


def _plural(n: int, word: str) -> str:
    return f"{n} {word}" if n == 1 else f"{n} {word}s"


def plot_episode(actions: np.ndarray, fps: float, panels: list[tuple[str, np.ndarray]], out: str | Path,
                 title: str = "") -> Path:
    """Write an image (PNG unless ``out`` names another matplotlib format) of one episode; returns its path.

    panels: (name, codes [T, 6]) pairs, drawn top to bottom on a shared time axis. The file is written
    atomically (a killed run leaves no half image).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from motionvla_jax.atomic import atomic_path

    actions = np.asarray(actions, dtype=np.float64)
    time_s = np.arange(len(actions) + 1) / fps
    path = np.vstack([np.zeros((1, 3)), np.cumsum(actions[:, :3], axis=0)])
    rotation = np.vstack([np.zeros((1, 3)), np.cumsum(actions[:, 3:6], axis=0)])
    texts = [codes_to_texts(codes) for _, codes in panels]
    names = sorted({t for ts in texts for t in ts}, key=lambda t: (t != "stop", t))
    styles = {name: label_style(name) for name in names}

    fig, axes = plt.subplots(2 * len(panels), 1, figsize=(13, 5.0 * len(panels) + 1.6), sharex=True,
                             squeeze=False, gridspec_kw={"height_ratios": [3, 2] * len(panels)})
    span = max(time_s[-1], 1e-9)
    for p, ((panel, codes), ts) in enumerate(zip(panels, texts)):
        ax, rot_ax = axes[2 * p, 0], axes[2 * p + 1, 0]
        starts, ends = segment_bounds(codes)
        for s, e in zip(starts, ends):
            colour, hatch = styles[ts[s]]
            for target in (ax, rot_ax):
                target.axvspan(time_s[s], time_s[e], facecolor=colour, alpha=0.45, lw=0, hatch=hatch,
                               edgecolor=(0.3, 0.3, 0.3, 0.5))
            if ts[s] == "stop":
                continue
            middle = (time_s[s] + time_s[e]) / 2
            if (e - s) / fps > 0.06 * span:
                ax.text(middle, 1.02, ts[s].replace(", ", "\n"), transform=ax.get_xaxis_transform(),
                        ha="center", va="bottom", fontsize=7)
            else:  # narrow segment: its name runs vertically inside the panel
                ax.text(middle, 0.98, ts[s], transform=ax.get_xaxis_transform(), rotation=90, ha="center",
                        va="top", fontsize=6, clip_on=True)
        for k, (axis, c) in enumerate(zip("xyz", ("tab:red", "tab:green", "tab:blue"))):
            ax.plot(time_s, path[:, k], color=c, lw=1.6, label=f"{axis} (cumulative)")
        for k, (axis, c) in enumerate(zip(("roll", "pitch", "yaw"), ("tab:purple", "tab:orange", "tab:cyan"))):
            rot_ax.plot(time_s, rotation[:, k], color=c, lw=1.4, label=f"{axis} (cumulative)")
        grip_ax = ax.twinx()
        grip_ax.step(time_s[:-1], actions[:, 6], where="post", color="black", lw=1.2, ls="--", label="gripper")
        grip_ax.set_ylim(-0.1, 1.1)
        grip_ax.set_ylabel("gripper command, dashed (1 = open)", fontsize=8)
        ax.set_ylabel("position (sum of actions)", fontsize=8)
        rot_ax.set_ylabel("rotation (sum of actions)\ntilt: roll or pitch; rotate: yaw", fontsize=8)
        ax.set_title(f"{panel}: {_plural(len(starts), 'segment')}", loc="left", fontsize=10, pad=28)
        ax.legend(loc="upper left", fontsize=7, ncol=3)
        rot_ax.legend(loc="upper left", fontsize=7, ncol=3)
    axes[-1, 0].set_xlabel("time (s)")
    handles = [plt.Rectangle((0, 0), 1, 1, facecolor=styles[n][0], hatch=styles[n][1], alpha=0.6, ec="grey")
               for n in names]
    fig.legend(handles, names, loc="lower center", ncol=min(4, max(len(names), 1)), fontsize=8, frameon=False)
    fig.suptitle((title + "\n" if title else "") + LOOK_AHEAD_NOTE, fontsize=10)
    rows = -(-len(names) // 4)
    fig.tight_layout(rect=(0, 0.03 + 0.02 * rows, 1, 1))
    out = Path(out)
    image_format = out.suffix.lstrip(".").lower() or "png"
    with atomic_path(out, out.suffix) as tmp:
        fig.savefig(tmp, dpi=110, format=image_format)
    plt.close(fig)
    return out
