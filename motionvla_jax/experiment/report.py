"""The experiment's outputs: ``results.json``, the paper-layout table, success / loss / rollout plots, one GIF per task.

Layout of the table (the paper's Tables 1-2): one row per arm, one column per target task, then Average and the
difference of each average to the "w/o motion" row, in points; cells are success % with the Wilson 95% interval over
the fixed initial states (``motionvla_client.results``, the same cells as the LIBERO client's tables).
"""

from __future__ import annotations

import dataclasses
import json
import textwrap
from pathlib import Path

import numpy as np

from motionvla_client.results import package_versions
from motionvla_jax.experiment.config import ARM_LABELS, BASELINE, ExperimentConfig, Layout


def _train_summary(workdir: Path) -> dict:
    from motionvla_jax.train.metrics import latest_rows, read_metrics

    rows = latest_rows(read_metrics(workdir))
    last = rows[-1] if rows else {}
    keys = ("loss", "motion_accuracy", "action_accuracy", "action_l1")
    return {"steps": last.get("step"), **{f"final_{k}": last.get(k) for k in keys if k in last}}


def build_results(config: ExperimentConfig, layout: Layout, data: dict, evals: dict, timing: dict) -> dict:
    from motionvla_client.results import rate_entry

    base = evals[BASELINE]["average"]
    arms = {}
    for arm, ev in evals.items():
        successes = sum(t["successes"] for t in ev["tasks"].values())
        episodes = sum(t["episodes"] for t in ev["tasks"].values())
        arms[arm] = {
            "label": ARM_LABELS[arm],
            "tasks": {task: {"success": t["success"], "ci95": t["ci95"], "episodes": t["episodes"],
                             "successes": t["successes"]} for task, t in ev["tasks"].items()},
            "average": ev["average"],
            "average_ci95": rate_entry(successes, episodes)["ci95"],
            "delta_vs_action_only": None if arm == BASELINE else 100 * (ev["average"] - base),
            "motion": ev["motion"],
            "train": _train_summary(layout.run(arm)),
            "evaluated_via": ev["via"],
            "infer_ms_per_step": ev["infer_ms_per_step"],
        }
    stage1 = {name: _train_summary(layout.run(name)) for name in ("stage1_adaptive", "stage1_fixed")
              if (layout.run(name) / "metrics.jsonl").is_file()}
    return {"experiment": "metaworld", "mode": config.mode, "arms": arms, "baseline": BASELINE, "stage1": stage1,
            "config": dataclasses.asdict(config), "data": data, "timing_s": timing,
            "versions": package_versions(("metaworld", "mujoco", "jax", "flax", "tensorflow-datasets", "openpi-client")),
            "plots": {"table": "table.md", "success": "success.png", "curves": "curves.png",
                      "strips": [f"strips/{t}.png" for t in config.target_tasks],
                      "rollouts": [f"rollouts/{t}.gif" for t in config.target_tasks]}}


def table_markdown(results: dict) -> str:
    from motionvla_client.results import paper_table

    arms = results["arms"]
    tasks = list(next(iter(arms.values()))["tasks"])
    order = [a for a in arms if a != BASELINE] + [BASELINE]
    rows = [(arms[a]["label"], {"columns": arms[a]["tasks"], "average": arms[a]["average"]}) for a in order]
    success = paper_table(rows, [(t, t) for t in tasks], baseline=order.index(BASELINE))
    lines = ["| arm | average success [95% CI] | held-out motion accuracy (exact / per axis) | closed-loop motion "
             "agreement (exact / per axis) | final train loss |", "|---|---|---|---|---|"]
    for a in order:
        r = arms[a]
        lo, hi = r["average_ci95"]
        held, agree = r["motion"]["heldout"], r["motion"]["closed_loop_agreement"]
        fmt = (lambda m: "–" if not m else f"{100 * m['exact']:.1f} / {100 * m['per_axis']:.1f} ({m['steps']} steps)")
        loss = r["train"].get("final_loss")
        lines.append(f"| {r['label']} | {100 * r['average']:.1f} [{100 * lo:.1f}, {100 * hi:.1f}] | {fmt(held)} | "
                     f"{fmt(agree)} | {'–' if loss is None else f'{loss:.3f}'} |")
    return success + "\n\n" + "\n".join(lines) + "\n"


def plot_success(results: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    arms = results["arms"]
    tasks = list(next(iter(arms.values()))["tasks"]) + ["average"]
    width = 0.8 / len(arms)
    fig, ax = plt.subplots(figsize=(2.2 + 1.6 * len(tasks), 4))
    for i, (arm, r) in enumerate(arms.items()):
        entries = [r["tasks"][t] for t in tasks[:-1]] + [{"success": r["average"], "ci95": r["average_ci95"]}]
        rates = np.array([e["success"] for e in entries]) * 100
        lo = rates - np.array([e["ci95"][0] for e in entries]) * 100
        hi = np.array([e["ci95"][1] for e in entries]) * 100 - rates
        x = np.arange(len(tasks)) + (i - (len(arms) - 1) / 2) * width
        ax.bar(x, rates, width, yerr=[lo, hi], capsize=3, label=r["label"])
    ax.set_xticks(np.arange(len(tasks)), tasks, rotation=15)
    ax.set_ylabel("closed-loop success % (95% CI)")
    ax.set_ylim(0, 105)
    ax.legend(fontsize=8)
    ax.set_title(f"Meta-World, {results['mode']} mode: success per target task")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def plot_strips(layout: Layout, arms: list[str], tasks: tuple[str, ...], out_dir: Path, columns: int = 8) -> None:
    """Per task: one row per arm, frames the policy saw, each titled with the motion text it generated."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    frames = {arm: np.load(layout.frames(arm)) for arm in arms}
    for task in tasks:
        rows = [a for a in arms if task in frames[a].files]
        if not rows:
            continue
        fig, axes = plt.subplots(len(rows), columns, figsize=(1.9 * columns, 2.3 * len(rows)), squeeze=False)
        for r, arm in enumerate(rows):
            images, motions = frames[arm][task], frames[arm][task + "::motions"]
            picks = np.unique(np.linspace(0, len(images) - 1, columns).round().astype(int))
            for c in range(columns):
                ax = axes[r, c]
                ax.axis("off")
                if c < len(picks):
                    t = picks[c]
                    ax.imshow(images[t])
                    text = str(motions[t]) or "(no motion: action only)"
                    ax.set_title(f"t={t}: " + "\n".join(textwrap.wrap(text, 22)), fontsize=6)
            ok = bool(frames[arm][task + "::success"])
            axes[r, 0].text(-0.1, 0.5, f"{arm}\n{'success' if ok else 'fail'}", transform=axes[r, 0].transAxes,
                            ha="right", va="center", fontsize=7)
        fig.suptitle(f"{task}: \"{_instruction(task)}\" (frames the policy saw, generated motion above each)",
                     fontsize=8)
        fig.tight_layout()
        fig.savefig(out_dir / f"{task}.png", dpi=110)
        plt.close(fig)


def write_gifs(layout: Layout, arm: str, tasks: tuple[str, ...], out_dir: Path, size: int = 192) -> None:
    from PIL import Image

    from motionvla_client.video import caption, write_gif

    out_dir.mkdir(parents=True, exist_ok=True)
    frames = np.load(layout.frames(arm))
    for task in tasks:
        if task not in frames.files:
            continue
        shown = []
        for image, text in zip(frames[task], frames[task + "::motions"]):
            big = np.asarray(Image.fromarray(image).resize((size, size), Image.BILINEAR))
            shown.append(caption(big, f"{arm}: {text}" if str(text) else arm))
        write_gif(str(out_dir / f"{task}.gif"), shown, fps=4)


def _instruction(task: str) -> str:
    from motionvla_jax.sim.metaworld_env import TASKS

    return TASKS[task]


def write_report(config: ExperimentConfig, layout: Layout, data: dict, evals: dict, timing: dict) -> dict:
    from motionvla_jax.train.plot import plot_metrics

    out = layout.out
    results = build_results(config, layout, data, evals, timing)
    (out / "table.md").write_text(table_markdown(results))
    plot_success(results, out / "success.png")
    runs = [layout.run(n) for n in ("stage1_adaptive", "stage1_fixed", *config.arms)
            if (layout.run(n) / "metrics.jsonl").is_file()]
    plot_metrics([str(r) for r in runs], out / "curves.png")
    plot_strips(layout, list(config.arms), config.target_tasks, out / "strips")
    gif_arm = "motion_pretrain" if "motion_pretrain" in config.arms else config.arms[0]
    write_gifs(layout, gif_arm, config.target_tasks, out / "rollouts")
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    return results


def summary_text(results: dict, out: Path) -> str:
    timing = results["timing_s"]
    spent = ", ".join(f"{k[:-2]} {v:.0f} s" for k, v in timing.items())
    return ("\n" + (out / "table.md").read_text()
            + f"\n({spent})\nresults: {out / 'results.json'}\ntable: {out / 'table.md'}\nplots: "
            f"{out / 'success.png'}, {out / 'curves.png'}, {out / 'strips'}/, {out / 'rollouts'}/ (one GIF per task)")
