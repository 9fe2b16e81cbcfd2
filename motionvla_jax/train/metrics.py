"""Where a run's numbers go: ``metrics.jsonl`` (one object per logged step), TensorBoard, the tqdm bar; and the
step timer behind tokens/s, step time, the data-wait share and MFU.

Only process 0 writes. Steps are dispatched asynchronously, so times are taken between logged steps, where the
metrics are fetched and the device has caught up: step time = wall time of the interval / its steps, data wait =
time spent in ``next(iterator)`` and ``to_global`` / the interval.
"""

from __future__ import annotations

import contextlib
import json
import logging
import time
from pathlib import Path
from typing import Any

from motionvla_jax.train.config import TrainConfig
from motionvla_jax.train.flops import peak_flops, step_flops

logger = logging.getLogger(__name__)

METRICS_FILE = "metrics.jsonl"
TENSORBOARD_DIR = "tensorboard"


class MetricsWriter:
    def __init__(self, workdir: Path, config: TrainConfig, *, process_index: int):
        self.active = process_index == 0
        self.config = config
        self.path = workdir / METRICS_FILE
        self._file = None
        self._tb = None
        if self.active:
            self._file = open(self.path, "a", buffering=1)  # line-buffered: a kill loses at most a partial line
            if config.log.tensorboard:
                from tensorboardX import SummaryWriter

                self._tb = SummaryWriter(str(workdir / TENSORBOARD_DIR))

    def log(self, step: int, values: dict[str, Any], *, eval_row: bool = False) -> None:
        if not self.active:
            return
        row = {"step": int(step), **({"eval": True} if eval_row else {}), **values}
        self._file.write(json.dumps(row) + "\n")
        if self._tb is not None:
            for name, value in values.items():
                if isinstance(value, (int, float)):
                    self._tb.add_scalar(name if not eval_row or name.startswith("eval/") else f"eval/{name}",
                                        value, step)

    @contextlib.contextmanager
    def progress(self, start: int, total: int):
        from tqdm.auto import tqdm

        bar = tqdm(total=total, initial=start, desc=self.config.name, unit="step", dynamic_ncols=True,
                   disable=not (self.active and self.config.log.progress))
        try:
            yield bar
        finally:
            bar.close()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
        if self._tb is not None:
            self._tb.close()


class StepTimer:
    """Interval timing between logged steps; tokens/s and MFU over the whole job."""

    def __init__(self, config: TrainConfig, mesh):
        self.tokens_per_step = config.batch_size * (config.model.num_patches + config.data.seq_len)
        self.flops_per_step = step_flops(config)
        self.peak, self.peak_source = peak_flops(list(mesh.devices.flatten()))
        self._last = time.perf_counter()
        self._steps = 0
        self._wait = 0.0

    @contextlib.contextmanager
    def waiting(self):
        start = time.perf_counter()
        try:
            yield
        finally:
            self._wait += time.perf_counter() - start

    def stepped(self) -> None:
        self._steps += 1

    def report(self, step: int) -> dict[str, float]:
        """Numbers of the interval since the previous report (the caller has just synced with the device)."""
        now = time.perf_counter()
        elapsed = max(now - self._last, 1e-9)
        steps = max(self._steps, 1)
        step_time = elapsed / steps
        out = {
            "step_time_s": step_time,
            "tokens_per_s": self.tokens_per_step / step_time,
            "data_wait_share": min(self._wait / elapsed, 1.0),
            "mfu": self.flops_per_step / step_time / self.peak,
        }
        self._last, self._steps, self._wait = now, 0, 0.0
        return out


def read_metrics(workdir: str | Path) -> list[dict[str, Any]]:
    """The rows of ``WORKDIR/metrics.jsonl``; a torn last line (a kill mid-write) is skipped with a warning."""
    path = Path(workdir) / METRICS_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no metrics (is {workdir} a training workdir?)")
    rows = []
    lines = path.read_text().splitlines()
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            if number == len(lines):
                logger.warning("%s: line %d is incomplete (a kill mid-write?); skipped", path, number)
                continue
            raise ValueError(f"{path}: line {number} is not JSON") from None
    return rows


def latest_rows(rows: list[dict[str, Any]], *, eval_rows: bool = False) -> list[dict[str, Any]]:
    """One row per step, the last written winning: a resumed run re-logs steps after its checkpoint."""
    by_step: dict[int, dict[str, Any]] = {}
    for row in rows:
        if bool(row.get("eval")) == eval_rows:
            by_step[int(row["step"])] = row
    return [by_step[s] for s in sorted(by_step)]
