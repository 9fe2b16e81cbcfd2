"""One episode's path and gripper over time, with its labelled segments coloured and named: the adaptive
labels above, the fixed baseline's below."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from motionvla_jax.motion.segments import segment_bounds
from motionvla_jax.motion.text import codes_to_texts


def plot_episode(actions: np.ndarray, fps: float, panels: list[tuple[str, np.ndarray]], out: str | Path,
                 title: str = "") -> Path:
    """Write a PNG of the xyz path (cumulative actions) and gripper with each panel's segments shaded.

    panels: (name, codes [T, 6]) pairs, drawn top to bottom on a shared time axis.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    actions = np.asarray(actions, dtype=np.float64)
    time_s = np.arange(len(actions) + 1) / fps
    path = np.vstack([np.zeros((1, 3)), np.cumsum(actions[:, :3], axis=0)])
    texts = [codes_to_texts(codes) for _, codes in panels]
    names = sorted({t for ts in texts for t in ts}, key=lambda t: (t != "stop", t))
    # Distinct hues first (tab10 without its grey), then two more qualitative sets; "stop" stays white.
    palette = [c for i, c in enumerate(plt.get_cmap("tab10").colors) if i != 7]
    palette += list(plt.get_cmap("Dark2").colors) + list(plt.get_cmap("Set1").colors)
    colour = {name: ("#ffffff" if name == "stop" else palette[i % len(palette)]) for i, name in enumerate(names)}

    fig, axes = plt.subplots(len(panels), 1, figsize=(13, 3.2 * len(panels) + 1.2), sharex=True, squeeze=False)
    for ax, (panel, codes), ts in zip(axes[:, 0], panels, texts):
        starts, ends = segment_bounds(codes)
        span = max(time_s[-1], 1e-9)
        for s, e in zip(starts, ends):
            ax.axvspan(time_s[s], time_s[e], color=colour[ts[s]], alpha=0.35, lw=0)
            if (e - s) / fps > 0.06 * span and ts[s] != "stop":
                ax.text((time_s[s] + time_s[e]) / 2, 1.02, ts[s].replace(", ", "\n"),
                        transform=ax.get_xaxis_transform(),
                        ha="center", va="bottom", fontsize=7)
        for k, (axis, c) in enumerate(zip("xyz", ("tab:red", "tab:green", "tab:blue"))):
            ax.plot(time_s, path[:, k], color=c, lw=1.6, label=f"{axis} (cumulative)")
        grip_ax = ax.twinx()
        grip_ax.step(time_s[:-1], actions[:, 6], where="post", color="black", lw=1.2, ls="--", label="gripper")
        grip_ax.set_ylim(-0.1, 1.1)
        grip_ax.set_ylabel("gripper command, dashed (1 = open)", fontsize=8)
        ax.set_ylabel("position (sum of actions)", fontsize=8)
        ax.set_title(f"{panel}: {len(starts)} segments", loc="left", fontsize=10, pad=28)
        ax.legend(loc="upper left", fontsize=7, ncol=3)
    axes[-1, 0].set_xlabel("time (s)")
    handles = [plt.Rectangle((0, 0), 1, 1, color=colour[n], alpha=0.5, ec="grey") for n in names]
    fig.legend(handles, names, loc="lower center", ncol=min(4, len(names)), fontsize=8, frameon=False)
    if title:
        fig.suptitle(title, fontsize=11)
    rows = -(-len(names) // 4)
    fig.tight_layout(rect=(0, 0.03 + 0.025 * rows, 1, 1))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
