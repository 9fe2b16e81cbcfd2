"""Success-rate plots with their 95% intervals: one run per task, or several runs side by side per column.

Why a picture: 40 LIBERO tasks (or 4 suites x several models) read faster as bars with whiskers than as a table,
and overlapping intervals show at a glance when two runs cannot be told apart. matplotlib is imported here only
(Agg backend), so the clients still run where it is missing; the callers then say no plot was written.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_run(summary: Mapping, path: str, names: Mapping[str, Mapping[str, str]] | None = None) -> None:
    """Horizontal bars, one per task (grouped by column), with Wilson 95% whiskers and k/n labels."""
    from motionvla_jax.atomic import atomic_path

    plt = _pyplot()
    rows = []
    for column, entry in summary["columns"].items():
        for task, t in entry["tasks"].items():
            label = (names or {}).get(column, {}).get(task, task)
            text = f"{column}: {label}"
            rows.append((text if len(text) <= 64 else text[:63] + "…", t))
    fig, ax = plt.subplots(figsize=(10, 0.32 * len(rows) + 1.4))
    y = range(len(rows))
    rates = [100 * t["success"] for _, t in rows]
    lo = [100 * (t["success"] - t["ci95"][0]) for _, t in rows]
    hi = [100 * (t["ci95"][1] - t["success"]) for _, t in rows]
    ax.barh(list(y), rates, xerr=[lo, hi], color="#4c72b0", ecolor="#333333", capsize=2)
    for i, (_, t) in enumerate(rows):
        ax.text(101, i, f"{t['successes']}/{t['episodes']}", va="center", fontsize=7)
    ax.set_yticks(list(y), [r[0] for r in rows], fontsize=7)
    ax.invert_yaxis()
    ax.set_xlim(0, 110)
    ax.set_xlabel("success rate (%), whiskers: Wilson 95% interval")
    ax.set_title(f"{summary.get('benchmark', '')}: {summary.get('label', 'policy')}", fontsize=10)
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=120)
    plt.close(fig)


def plot_table(rows: Sequence[tuple[str, Mapping]], columns: Sequence[tuple[str, str]], path: str) -> None:
    """Grouped bars: one group per column (suite / task), one bar per run, Wilson 95% whiskers."""
    from motionvla_jax.atomic import atomic_path

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(1.6 * len(columns) + 2, 4))
    width = 0.8 / max(1, len(rows))
    for r, (label, result) in enumerate(rows):
        xs, rates, lo, hi = [], [], [], []
        for c, (key, _) in enumerate(columns):
            entry = result.get("columns", {}).get(key)
            if entry is None:
                continue
            xs.append(c + (r - (len(rows) - 1) / 2) * width)
            rates.append(100 * entry["success"])
            lo.append(100 * (entry["success"] - entry["ci95"][0]))
            hi.append(100 * (entry["ci95"][1] - entry["success"]))
        ax.bar(xs, rates, width, yerr=[lo, hi], capsize=3, label=label)
    ax.set_xticks(range(len(columns)), [h for _, h in columns])
    ax.set_xlim(-0.6, len(columns) - 0.4)
    ax.set_ylim(0, 105)
    ax.set_ylabel("success rate (%)")
    ax.legend(fontsize=8)
    ax.set_title("whiskers: Wilson 95% interval", fontsize=9)
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=120)
    plt.close(fig)
