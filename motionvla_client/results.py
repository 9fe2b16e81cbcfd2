"""Success records -> per-task / per-suite rates with 95% intervals, JSON, and tables in the paper's layouts.

Why one module for both benchmarks: LIBERO (paper Table 1: Spatial | Object | Goal | Long | Average | Δ Avg.) and
SimplerEnv (Table 2: Spoon/Towel | Carrot/Plate | Stack Blocks | Eggplant/Basket | Average | Δ Avg.) are the same
shape: columns are groups of episodes, a row is one model, Δ compares a row with a baseline row. A results file is
``{"benchmark", "columns": {COLUMN: {"tasks": {TASK: {"success", "ci95", "episodes", "successes"}}, "success",
"ci95", "episodes", "successes"}}, "average", ...}``; issue 11's experiment uses the same per-task record.
The average is the mean of the column rates (the paper's "Average"), over the columns that were run.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

from motionvla_client.errors import EvalError
from motionvla_client.stats import wilson_interval
from motionvla_jax.atomic import write_text  # stdlib-only leaf: no jax


@dataclasses.dataclass(frozen=True)
class EpisodeRecord:
    """One finished episode: where it belongs (column = suite or Simpler task), whether it succeeded, what it did."""

    column: str
    task: str
    trial: int
    success: bool
    steps: int
    seconds: float = 0.0
    motions: tuple[str, ...] = ()
    instruction: str = ""

    def key(self) -> tuple[str, str, int]:
        return self.column, self.task, self.trial

    def to_json(self) -> dict:
        return dataclasses.asdict(self) | {"motions": list(self.motions)}

    @classmethod
    def from_json(cls, d: Mapping) -> EpisodeRecord:
        try:
            return cls(column=str(d["column"]), task=str(d["task"]), trial=int(d["trial"]),
                       success=bool(d["success"]), steps=int(d["steps"]), seconds=float(d.get("seconds", 0.0)),
                       motions=tuple(d.get("motions", ())), instruction=str(d.get("instruction", "")))
        except (KeyError, TypeError, ValueError) as err:
            raise EvalError(f"episode record {dict(d)!r}: bad or missing field ({err})") from None


def rate_entry(successes: int, episodes: int) -> dict:
    """``{"success", "ci95", "episodes", "successes"}`` with the Wilson 95% interval."""
    lo, hi = wilson_interval(successes, episodes)
    return {"success": successes / episodes if episodes else 0.0, "ci95": [lo, hi], "episodes": episodes,
            "successes": successes}


def summarize(records: Iterable[EpisodeRecord], column_order: Sequence[str], task_order: Mapping[str, Sequence[str]],
              *, benchmark: str, extra: Mapping | None = None) -> dict:
    """Per-task and per-column rates (columns and tasks in the given order; unseen ones left out) and the average."""
    by_task: dict[tuple[str, str], list[bool]] = {}
    for r in records:
        by_task.setdefault((r.column, r.task), []).append(r.success)
    columns = {}
    for column in column_order:
        tasks = {t: rate_entry(sum(by_task[column, t]), len(by_task[column, t]))
                 for t in task_order.get(column, ()) if (column, t) in by_task}
        if not tasks:
            continue
        k = sum(t["successes"] for t in tasks.values())
        n = sum(t["episodes"] for t in tasks.values())
        columns[column] = rate_entry(k, n) | {"tasks": tasks}
    rates = [c["success"] for c in columns.values()]
    out = {"benchmark": benchmark, "columns": columns,
           "average": sum(rates) / len(rates) if rates else None,
           "episodes": sum(c["episodes"] for c in columns.values())}
    return out | dict(extra or {})


def _pct(x: float) -> str:
    return f"{100 * x:.1f}"


def _cell(entry: Mapping | None) -> str:
    if entry is None:
        return "–"
    lo, hi = entry["ci95"]
    return f"{_pct(entry['success'])} [{_pct(lo)}, {_pct(hi)}]"


def paper_table(rows: Sequence[tuple[str, Mapping]], columns: Sequence[tuple[str, str]],
                baseline: int | None = None) -> str:
    """Markdown table in the paper's layout: one row per (label, results), cells "rate [95% CI]" in percent.

    ``columns`` are (results column key, header); Average is the mean of the column rates; Δ Avg. is each row's
    average minus the baseline row's (index into ``rows``), in points.
    """
    header = ["Model"] + [h for _, h in columns] + ["Average"] + (["Δ Avg."] if baseline is not None else [])
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] * len(header)) + "|"]
    averages = [r.get("average") for _, r in rows]
    if baseline is not None and not 0 <= baseline < len(rows):
        raise EvalError(f"baseline row {baseline} is not one of the {len(rows)} rows")
    for i, (label, result) in enumerate(rows):
        cells = [label] + [_cell(result.get("columns", {}).get(key)) for key, _ in columns]
        cells.append("–" if averages[i] is None else _pct(averages[i]))
        if baseline is not None:
            base = averages[baseline]
            cells.append("–" if i == baseline or base is None or averages[i] is None
                         else f"{100 * (averages[i] - base):+.1f}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def task_table(result: Mapping, column: str, names: Mapping[str, str] | None = None) -> str:
    """Markdown per-task table of one column (suite): task, successes / episodes, rate [95% CI]."""
    entry = result.get("columns", {}).get(column)
    if entry is None:
        return ""
    lines = [f"| {column} task | successes | success % [95% CI] |", "|---|---|---|"]
    for task, t in entry["tasks"].items():
        label = (names or {}).get(task, task)
        lines.append(f"| {label} | {t['successes']}/{t['episodes']} | {_cell(t)} |")
    lines.append(f"| **all** | {entry['successes']}/{entry['episodes']} | {_cell(entry)} |")
    return "\n".join(lines)


class EpisodeLog:
    """``OUT/episodes.jsonl``, one line per finished episode, and ``OUT/run.json``, the settings of the run.

    Why: a full LIBERO run is 2,000 episodes; a killed run started again with the same ``--out`` skips what is done
    (``done``), and refuses to mix in episodes of other settings.
    """

    def __init__(self, out: Path, settings: Mapping):
        self.path = out / "episodes.jsonl"
        run_file = out / "run.json"
        settings = json.loads(json.dumps(settings))
        if run_file.exists():
            try:
                previous = json.loads(run_file.read_text())
            except (OSError, ValueError) as err:
                raise EvalError(f"{run_file}: unreadable run settings ({err}); use a new --out") from None
            if previous != settings:
                changed = sorted(k for k in set(previous) | set(settings) if previous.get(k) != settings.get(k))
                inner = previous.get("config", {}), settings.get("config", {})
                if isinstance(inner[0], dict) and isinstance(inner[1], dict):
                    changed += sorted(k for k in set(inner[0]) | set(inner[1]) if inner[0].get(k) != inner[1].get(k))
                raise EvalError(f"{out}: holds a run with other settings ({', '.join(changed)}); use a new --out")
        else:
            write_json(str(run_file), settings)
        self.done: dict[tuple[str, str, int], EpisodeRecord] = {}
        if self.path.exists():
            lines = self.path.read_text().splitlines()
            for n, line in enumerate(lines, 1):
                if not line.strip():
                    continue
                try:
                    record = EpisodeRecord.from_json(json.loads(line))
                except json.JSONDecodeError:
                    if n == len(lines):  # the line a kill cut short: drop it, that episode runs again
                        write_text(self.path, "".join(x + "\n" for x in lines[:-1]))
                        break
                    raise EvalError(f"{self.path}:{n}: not a JSON episode record") from None
                self.done[record.key()] = record

    def append(self, record: EpisodeRecord) -> None:
        with open(self.path, "a") as f:
            f.write(json.dumps(record.to_json()) + "\n")
        self.done[record.key()] = record


def package_versions(names: Sequence[str]) -> dict:
    """Installed versions of the simulator stack (None when absent), recorded with every result."""
    from importlib import metadata

    out: dict = {}
    for name in names:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def write_outputs(out: Path, summary: Mapping, markdown: str, *, plot: bool = False) -> None:
    """``results.json`` and ``results.md`` of a run (both atomic); with ``plot``, ``results.png`` too."""
    write_json(str(out / "results.json"), summary)
    write_text(out / "results.md", markdown)
    if plot and summary["columns"]:
        try:
            import matplotlib  # noqa: F401
        except ImportError:  # absent from a simulator's own environment
            print(f"{out}: matplotlib is not installed, no results.png")
            return
        from motionvla_client.plots import plot_run

        plot_run(summary, str(out / "results.png"), summary.get("instructions"))


def write_json(path: str, obj: Mapping) -> None:
    """Atomic JSON write, so an interrupted run never leaves half a results file."""
    write_text(path, json.dumps(obj, indent=2) + "\n")


def read_results(path: str) -> dict:
    """A results.json written by ``motionvla eval``; one clear error for anything else."""
    try:
        with open(path) as f:
            result = json.load(f)
    except json.JSONDecodeError as err:
        raise EvalError(f"{path}: not a JSON results file ({err})") from None
    if not isinstance(result, dict) or "columns" not in result or "benchmark" not in result:
        raise EvalError(f"{path}: not a `motionvla eval` results file (no 'benchmark' / 'columns')")
    return result
