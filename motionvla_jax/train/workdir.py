"""One workdir, one run: the lock a running job holds on its workdir, and the check that a resume is the same run.

Why: two jobs on one workdir interleave checkpoints and metrics, and a workdir resumed under another preset or stage
silently mixes two runs (its ``config.json`` overwritten, the older checkpoints pruned). Both are refused before
anything of the run is written:

* ``WorkdirLock``: an exclusive ``fcntl.flock`` on ``WORKDIR/.lock``, held for the whole run. The kernel drops it
  when the process ends however it ends (kill -9 included), so a dead run never leaves a stale lock; the file's
  content (pid, host, start time) only names the holder in the refusal. On a multi-host job only process 0 takes
  it. NFSv4 (and v3 with lockd) carries ``flock`` across hosts; a filesystem without locks (Lustre mounted without
  ``-o flock``) is reported with one warning and the run goes on unlocked.
* ``resume_conflicts``: the dotted fields in which a new config differs from the run the workdir holds, apart from
  the fields a resume may change (``RESUMABLE``: length, logging, checkpoint cadence, evaluation, mesh, data
  location and loader threads).
"""

from __future__ import annotations

import dataclasses
import errno
import json
import logging
import os
import socket
import time
from pathlib import Path
from typing import Any

from motionvla_jax.train.config import TrainConfig, TrainConfigError

logger = logging.getLogger(__name__)

LOCK_FILE = ".lock"
CONFIG_FILE = "config.json"
# Dotted config paths (and everything below them) that may differ between a run and its resume: they change how
# long, how often or where, never what is computed (resuming on another mesh or device count is supported).
RESUMABLE = ("steps", "max_targets", "micro_batch_per_device", "log", "checkpoint", "eval", "mesh",
             "data.data_dir", "data.num_workers", "data.read_threads", "data.prefetch", "data.episode_cache",
             "data.log_every_s")


class WorkdirBusyError(TrainConfigError):
    """The workdir is locked by another running job; the message names the workdir and the holder."""


class ResumeMismatchError(TrainConfigError):
    """The workdir holds a run of another config; the message names the workdir and the differing fields."""


class WorkdirLock:
    """``with WorkdirLock(workdir):`` holds ``WORKDIR/.lock`` exclusively, or raises ``WorkdirBusyError``."""

    def __init__(self, workdir: str | os.PathLike):
        self.path = Path(workdir) / LOCK_FILE
        self._fd: int | None = None

    def acquire(self) -> WorkdirLock:
        import fcntl

        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read_holder(fd)
            os.close(fd)
            raise WorkdirBusyError(f"--workdir {self.path.parent}: in use by another training run ({holder}; lock "
                                   f"{self.path}); one workdir takes one run at a time: wait for it, stop it, or "
                                   f"pass another --workdir") from None
        except OSError as err:
            if err.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL):
                os.close(fd)
                raise
            logger.warning("%s: the filesystem cannot lock (%s); this run is not protected against a second job on "
                           "the same workdir", self.path, err.strerror or err)
        os.ftruncate(fd, 0)
        os.write(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                                 "since": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())}).encode() + b"\n")
        self._fd = fd
        return self

    def release(self) -> None:
        """Closing the descriptor drops the lock; the file stays (removing it would race a waiting opener)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> WorkdirLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def _read_holder(fd: int) -> str:
    try:
        info = json.loads(os.pread(fd, 4096, 0).decode() or "{}")
        return f"pid {int(info['pid'])} on host {info['host']}, since {info['since']}"
    except (OSError, ValueError, KeyError, TypeError):
        return "a process that has not written its name yet"


def _diff(a: Any, b: Any, prefix: str = "") -> list[str]:
    """Dotted paths at which two JSON trees differ (a key present on one side only counts)."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for key in sorted(set(a) | set(b)):
            out += _diff(a.get(key), b.get(key), f"{prefix}.{key}" if prefix else key)
        return out
    return [] if a == b else [prefix]


def changed_fields(old: dict, new: dict) -> list[str]:
    """Every dotted field in which two saved configs (``TrainConfig.to_dict()``) differ."""
    return _diff(old, new)


def resume_conflicts(old: dict, new: dict) -> list[str]:
    """The changed fields a resume may not change (anything outside ``RESUMABLE``)."""
    return [f for f in changed_fields(old, new)
            if not any(f == r or f.startswith(r + ".") for r in RESUMABLE)]


def holds_run(workdir: Path) -> bool:
    """Whether the workdir holds training output: a checkpoint step directory or logged metrics."""
    from motionvla_jax.train.checkpoint import checkpoint_dir
    from motionvla_jax.train.metrics import METRICS_FILE

    steps = checkpoint_dir(workdir)
    if steps.is_dir() and any(p.name.isdigit() for p in steps.iterdir()):
        return True
    metrics = workdir / METRICS_FILE
    return metrics.is_file() and metrics.stat().st_size > 0


def saved_config(workdir: Path) -> tuple[dict | None, str]:
    """``(config dict, where it was read)`` of the run in ``workdir``: ``config.json``, else (missing or unreadable)
    the ``assets`` of the newest checkpoint that holds one; ``(None, reason)`` when neither can be read."""
    path = workdir / CONFIG_FILE
    problem = f"{path} is missing"
    if path.is_file():
        try:
            old = json.loads(path.read_text())
            TrainConfig.from_dict(old, source=str(path))
            return old, str(path)
        except (ValueError, OSError) as err:
            problem = f"{path} is unreadable ({' '.join(str(err).split())[:200]})"
    from motionvla_jax.train.checkpoint import newest_assets_config

    found = newest_assets_config(workdir)
    if found is not None:
        return found
    return None, problem


def check_resume(workdir: Path, config: TrainConfig) -> None:
    """Raises ``ResumeMismatchError`` if ``workdir`` holds a run whose config differs from ``config`` in a field a
    resume may not change. Reads only; a workdir without training output is a fresh start."""
    if not workdir.is_dir() or not holds_run(workdir):
        return
    old, where = saved_config(workdir)
    if old is None:
        raise ResumeMismatchError(f"--workdir {workdir}: holds a run but {where}, and no checkpoint records its "
                                  f"config: cannot tell whether this run may resume it; use another --workdir")
    old = TrainConfig.from_dict(old, source=where).to_dict()  # missing newer fields read as their defaults
    conflicts = resume_conflicts(old, config.to_dict())
    if conflicts:
        shown = ", ".join(f"{f} ({_value(old, f)} -> {_value(config.to_dict(), f)})" for f in conflicts[:8])
        more = f" and {len(conflicts) - 8} more" if len(conflicts) > 8 else ""
        raise ResumeMismatchError(
            f"--workdir {workdir}: holds a run of another config ({where}); a resume may change only "
            f"{', '.join(RESUMABLE)}; this one differs in {shown}{more}; nothing was written: use another "
            f"--workdir, or the saved config")


def _value(tree: dict, dotted: str) -> str:
    node: Any = tree
    for key in dotted.split("."):
        if not isinstance(node, dict) or key not in node:
            return "absent"
        node = node[key]
    text = json.dumps(node)
    return text if len(text) <= 40 else text[:37] + "..."


@dataclasses.dataclass
class Claim:
    """What ``claim`` returns: the held lock (process 0 only) to release when the run ends."""

    lock: WorkdirLock | None

    def release(self) -> None:
        if self.lock is not None:
            self.lock.release()


def claim(workdir: Path, config: TrainConfig, *, process_index: int) -> Claim:
    """Process 0: creates the workdir, takes its lock and checks a resume (in that order, before anything of the
    run is written). Raises ``WorkdirBusyError`` / ``ResumeMismatchError``; other processes get ``Claim(None)``."""
    if process_index != 0:
        return Claim(None)
    from motionvla_jax.atomic import output_error

    try:
        workdir.mkdir(parents=True, exist_ok=True)
        lock = WorkdirLock(workdir).acquire()
    except OSError as err:
        raise output_error(workdir, err) from None
    try:
        check_resume(workdir, config)
    except BaseException:
        lock.release()
        raise
    return Claim(lock)
