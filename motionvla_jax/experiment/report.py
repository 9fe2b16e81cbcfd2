"""The experiment's outputs: ``results.json``, the paper-layout tables, success / loss / rollout plots, GIFs.

Main table (the paper's Tables 1-2): one row per arm, one column per target task, then Average and the difference
of each average to the "w/o motion" row, in points. A cell is the success % averaged over the arm's seeds and the
fixed initial states, ± the spread over seeds, with a 95% interval over seeds x initial states (``stats``). Then:
paired comparisons of every arm against action pretraining and against w/o motion (same initial states), motion
accuracies, success and control rate with and without the motion text, and the steering check per word.
``results.json`` holds all of it; each arm x seed's own closed-loop results are ``eval/ARM/seedS/results.json``.
"""

from __future__ import annotations

import dataclasses
import json
import textwrap
from pathlib import Path

import numpy as np

from motionvla_client.results import package_versions
from motionvla_jax.experiment import stats
from motionvla_jax.experiment.config import ARM_LABELS, BASELINE, RIVAL, ExperimentConfig, Layout


def _train_summary(workdir: Path) -> dict:
    from motionvla_jax.train.metrics import latest_rows, read_metrics

    rows = latest_rows(read_metrics(workdir))
    last = rows[-1] if rows else {}
    keys = ("loss", "motion_accuracy", "action_accuracy", "action_l1")
    return {"steps": last.get("step"), **{f"final_{k}": last.get(k) for k in keys if k in last}}


def _matrices(runs: dict, tasks) -> list[np.ndarray]:
    return [stats.success_matrix({s: ev["episodes"] for s, ev in runs.items()}, t) for t in tasks]


def _aggregate(runs: dict, tasks) -> dict:
    """Per task and on average: mean, spread, 95% interval over seeds x initial states; control rate."""
    mats = _matrices(runs, tasks)
    ms = [ev["infer_ms_per_step"] for ev in runs.values() if ev.get("infer_ms_per_step")]
    ms_median = float(np.median(ms)) if ms else None
    return {"tasks": {t: stats.summarize([m]) for t, m in zip(tasks, mats)}, "average": stats.summarize(mats),
            "infer_ms_per_step": ms_median, "control_hz": 1000.0 / ms_median if ms_median else None}


def build_results(config: ExperimentConfig, layout: Layout, data: dict, evals: dict, timing: dict, *,
                  skips: dict | None = None, steering: dict | None = None) -> dict:
    """``evals``: {arm: {seed: evaluate_arm's dict}}; ``skips`` the same for the skip-motion variant;
    ``steering``: {arm: steer_arm's dict}."""
    tasks = list(config.target_tasks)
    skips, steering = skips or {}, steering or {}
    mats = {arm: _matrices(runs, tasks) for arm, runs in evals.items()}
    base = stats.summarize(mats[BASELINE])["success"]
    arms = {}
    for arm, runs in evals.items():
        agg = _aggregate(runs, tasks)
        first = runs[min(runs)]
        paired = {f"vs_{ref}": stats.paired(mats[arm], mats[ref]) for ref in (BASELINE, RIVAL)
                  if ref in evals and ref != arm}
        arms[arm] = {
            "label": ARM_LABELS[arm], "seeds": sorted(runs),
            "tasks": agg["tasks"], "average": agg["average"]["success"], "average_summary": agg["average"],
            "average_ci95": agg["average"]["ci95"],
            "delta_vs_action_only": None if arm == BASELINE else 100 * (agg["average"]["success"] - base),
            "paired": paired,
            "per_seed": {str(s): {"tasks": ev["tasks"], "average": ev["average"],
                                  "results": str(layout.eval(arm, s).relative_to(layout.out)),
                                  "train": _train_summary(layout.run(arm, s))} for s, ev in runs.items()},
            "motion": first["motion"], "train": _train_summary(layout.run(arm, min(runs))),
            "evaluated_via": first["via"], "infer_ms_per_step": agg["infer_ms_per_step"],
            "control_hz": agg["control_hz"],
        }
        if arm in skips and skips[arm]:
            skip = _aggregate(skips[arm], tasks)
            arms[arm]["skip_motion"] = {"tasks": skip["tasks"], "average": skip["average"]["success"],
                                        "average_summary": skip["average"],
                                        "infer_ms_per_step": skip["infer_ms_per_step"],
                                        "control_hz": skip["control_hz"],
                                        "paired_vs_speaking": stats.paired(_matrices(skips[arm], tasks), mats[arm])}
    stage1 = {}
    for run_dir in sorted((layout.out / "runs").glob("**/stage1_*-seed*")):
        if (run_dir / "metrics.jsonl").is_file():
            stage1[str(run_dir.relative_to(layout.out / "runs"))] = _train_summary(run_dir)
    return {"experiment": "metaworld", "mode": config.mode, "sources": config.sources, "arms": arms,
            "baseline": BASELINE, "rival": RIVAL, "stage1": stage1,
            "steering": {arm: s["words"] for arm, s in steering.items()},
            "config": json.loads(json.dumps(dataclasses.asdict(config))),
            "data": data, "timing_s": timing,
            "versions": package_versions(("metaworld", "mujoco", "jax", "flax", "tensorflow-datasets", "openpi-client")),
            "plots": {"table": "table.md", "success": "success.png", "curves": "curves.png",
                      "strips": [f"strips/{t}.png" for t in config.target_tasks],
                      "rollouts": [f"rollouts/{t}.gif" for t in config.target_tasks]}}


def _pct(x: float | None) -> str:
    return "–" if x is None else f"{100 * x:.1f}"


def _summary_cell(entry: dict) -> str:
    lo, hi = entry["ci95"]
    spread = f" ± {100 * entry['spread']:.1f}" if entry["seeds"] > 1 else ""
    return f"{_pct(entry['success'])}{spread} [{_pct(lo)}, {_pct(hi)}]"


FULL_MODE_ADDS = ("Full mode (`motionvla experiment metaworld --full`, about 2 hours on 2 cores) adds: four target "
                  "tasks, 20 initial states each, stage-1 sources from three robots that disagree in rate, units, "
                  "axes and gripper (`--discrepant`), action pretraining, raw motion and motion-drop arms, 3 seeds "
                  "of the two pretrainings and w/o motion, paired comparisons and the steering check.")


def table_markdown(results: dict) -> str:
    arms = results["arms"]
    tasks = list(next(iter(arms.values()))["tasks"])
    order = [a for a in arms if a != BASELINE] + [BASELINE]
    base = arms[BASELINE]["average"]
    header = ["Model", "seeds"] + tasks + ["Average", "Δ Avg."]
    lines = [f"Stage-1 sources: {results['sources']}. Cells: success % (mean over seeds x initial states) ± spread "
             "over seeds [95% interval over seeds x initial states].", "",
             "| " + " | ".join(header) + " |", "|" + "|".join(["---"] * len(header)) + "|"]
    for a in order:
        r = arms[a]
        delta = "–" if a == BASELINE else f"{100 * (r['average'] - base):+.1f}"
        lines.append("| " + " | ".join([r["label"], str(len(r["seeds"]))] + [_summary_cell(r["tasks"][t])
                                        for t in tasks] + [_summary_cell(r["average_summary"]), delta]) + " |")
    refs = [ref for ref in (RIVAL, BASELINE) if ref in arms]
    lines += ["", "Paired on the same initial states (Δ points [95% interval]; states won / lost / tied; "
              "sign-test p):", "", "| arm | " + " | ".join(f"vs {arms[ref]['label']}" for ref in refs) + " |",
              "|---|" + "---|" * len(refs)]
    for a in order:
        cells = []
        for ref in refs:
            p = arms[a]["paired"].get(f"vs_{ref}")
            cells.append("–" if p is None else f"{p['delta']:+.1f} [{p['ci95'][0]:+.1f}, {p['ci95'][1]:+.1f}]; "
                                              f"{p['wins']}/{p['losses']}/{p['ties']}; p={p['sign_test_p']:.2g}")
        lines.append(f"| {arms[a]['label']} | " + " | ".join(cells) + " |")
    lines += ["", "| arm | held-out motion accuracy (exact / per axis) | closed-loop motion agreement (exact / per "
              "axis) | final train loss | control rate (policy calls / s) |", "|---|---|---|---|---|"]
    fmt = (lambda m: "–" if not m else f"{100 * m['exact']:.1f} / {100 * m['per_axis']:.1f} ({m['steps']} steps)")
    for a in order:
        r = arms[a]
        loss = r["train"].get("final_loss")
        hz = r.get("control_hz")
        lines.append(f"| {r['label']} | {fmt(r['motion']['heldout'])} | {fmt(r['motion']['closed_loop_agreement'])} | "
                     f"{'–' if loss is None else f'{loss:.3f}'} | {'–' if not hz else f'{hz:.0f}'} |")
    skipped = [a for a in order if "skip_motion" in arms[a]]
    if skipped:
        lines += ["", "Motion you can skip: the same checkpoints speaking motion, and decoding the action without "
                  "the motion text:", "", "| arm | speaking motion: success / calls per s | without motion text: "
                  "success / calls per s | paired Δ (without - speaking) |", "|---|---|---|---|"]
        for a in skipped:
            r, k = arms[a], arms[a]["skip_motion"]
            p = k["paired_vs_speaking"]
            lines.append(f"| {r['label']} | {_summary_cell(r['average_summary'])} / {r['control_hz'] or 0:.0f} | "
                         f"{_summary_cell(k['average_summary'])} / {k['control_hz'] or 0:.0f} | {p['delta']:+.1f} "
                         f"[{p['ci95'][0]:+.1f}, {p['ci95'][1]:+.1f}] |")
    for arm, words in results.get("steering", {}).items():
        lines += ["", f"Motion you can steer ({arms[arm]['label']}, seed {arms[arm]['seeds'][0]}): a forced "
                  "direction word; the share of the next steps the hand moved that way, against the share of "
                  "free-running steps that did:", "", "| word | followed % | free-running base rate % | "
                  "mean move along it (mm / step) | steps |", "|---|---|---|---|---|"]
        for word, w in words.items():
            lines.append(f"| {word} | {_pct(w['followed'])} | {_pct(w['base_rate'])} | {w['mean_move_mm']:+.1f} | "
                         f"{w['steps']} |")
    if results["mode"] != "full":
        lines += ["", FULL_MODE_ADDS]
    return "\n".join(lines) + "\n"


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
    ax.set_ylabel("closed-loop success % (95% interval, seeds x states)")
    ax.set_ylim(0, 105)
    ax.legend(fontsize=8)
    ax.set_title(f"Meta-World, {results['mode']} mode, {results['sources']} sources: success per target task")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def plot_strips(layout: Layout, arms: list[str], tasks: tuple[str, ...], out_dir: Path, columns: int = 8,
                seed: int = 0) -> None:
    """Per task: one row per arm (its seed ``seed``), frames the policy saw, each titled with the motion text it
    generated."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    frames = {arm: np.load(layout.frames(arm, seed)) for arm in arms}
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


def write_gifs(layout: Layout, arm: str, tasks: tuple[str, ...], out_dir: Path, size: int = 192,
               seed: int = 0) -> None:
    from PIL import Image

    from motionvla_client.video import caption, write_gif

    out_dir.mkdir(parents=True, exist_ok=True)
    frames = np.load(layout.frames(arm, seed))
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


def write_report(config: ExperimentConfig, layout: Layout, data: dict, evals: dict, timing: dict, *,
                 skips: dict | None = None, steering: dict | None = None) -> dict:
    from motionvla_jax.atomic import write_text
    from motionvla_jax.train.plot import plot_metrics

    out = layout.out
    results = build_results(config, layout, data, evals, timing, skips=skips, steering=steering)
    write_text(out / "table.md", table_markdown(results))
    plot_success(results, out / "success.png")
    seed = config.seed
    runs = [layout.run(n, seed) for n in ("stage1_adaptive", "stage1_fixed", "stage1_action", *config.arms)
            if (layout.run(n, seed) / "metrics.jsonl").is_file()]
    plot_metrics([str(r) for r in runs], out / "curves.png")
    plot_strips(layout, list(config.arms), config.target_tasks, out / "strips", seed=seed)
    gif_arm = "motion_pretrain" if "motion_pretrain" in config.arms else config.arms[0]
    write_gifs(layout, gif_arm, config.target_tasks, out / "rollouts", seed=seed)
    write_text(out / "results.json", json.dumps(results, indent=2) + "\n")
    return results


def summary_text(results: dict, out: Path) -> str:
    timing = results["timing_s"]
    spent = ", ".join(f"{k[:-2]} {v:.0f} s" for k, v in timing.items())
    return ("\n" + (out / "table.md").read_text()
            + f"\n({spent})\nresults: {out / 'results.json'}\ntable: {out / 'table.md'}\nplots: "
            f"{out / 'success.png'}, {out / 'curves.png'}, {out / 'strips'}/, {out / 'rollouts'}/ (one GIF per task)")
