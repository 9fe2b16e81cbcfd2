"""Atomic writes (temp file + rename) for every file a reader trusts, output errors that name the path, and the
one checked JSON read.

A kill (or a full disk) in the middle of a plain ``write_text`` leaves half a file that the next reader trusts;
writing beside the target under a name unique to this writer and renaming it over the target means a reader sees
the old file or the whole new one, never a mix. Directories work the same way: ``atomic_dir`` builds into a
sibling ``NAME.partial-PID-XXXX`` and renames it into place when done, so a half-written output directory is never
mistaken for a finished one (``remove_stale_partials`` clears what a killed writer left behind).

``read_json`` is the other half: a JSON file a reader needs is either the object it expects or one error naming
the file. This module is a leaf (standard library only): every room that writes output files uses it, including
``motion`` and ``convert``, which import nothing of ``data``.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import uuid
from collections.abc import Iterator
from pathlib import Path

PARTIAL_TAG = ".partial-"


def read_json(path: str | os.PathLike, *, expect: type | None = dict, error: type[Exception] = ValueError):
    """The content of JSON file ``path``; a missing file is ``FileNotFoundError``, invalid JSON or (with
    ``expect``) another top-level type is one ``error`` naming the file."""
    path = Path(path)
    if path.is_dir():
        raise error(f"{path}: is a directory, not a JSON file")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        content = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise error(f"{path}: not valid JSON ({err})") from None
    if expect is not None and not isinstance(content, expect):
        raise error(f"{path}: expected a JSON {'object' if expect is dict else expect.__name__}, got "
                    f"{type(content).__name__}")
    return content


class OutputError(OSError):
    """An output file or directory that cannot be written; the message names it and says why."""

    def __str__(self) -> str:
        return self.args[0] if self.args else super().__str__()


def output_error(path: str | os.PathLike, err: OSError) -> OutputError:
    """``OutputError`` for ``path`` from the ``OSError`` a write raised (a full disk names no file by itself)."""
    reason = err.strerror or str(err)
    if err.errno in (errno.EEXIST, errno.ENOTDIR):
        blocker = _file_in_the_way(Path(path))
        if blocker is not None:
            reason = f"{blocker} is a file, not a directory"
    out = OutputError(f"cannot write {os.fspath(path)}: {reason}")
    out.errno, out.strerror, out.filename = err.errno, reason, os.fspath(path)
    return out


def _file_in_the_way(path: Path) -> Path | None:
    """The nearest existing ancestor of ``path`` (or ``path`` itself) that is not a directory, if any."""
    for candidate in (path, *path.parents):
        if candidate.exists() or candidate.is_symlink():
            return None if candidate.is_dir() else candidate
    return None


def ensure_dir(path: str | os.PathLike) -> Path:
    """``mkdir -p`` for an output directory; a failure is an ``OutputError`` naming the path and why."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise output_error(path, err) from None
    return path


def temp_path(target: Path, suffix: str = "") -> Path:
    """A temp name beside ``target`` unique to this writer (hosts of one job build the same cache together).

    ``suffix`` keeps an extension a writer insists on (``np.savez`` appends ``.npz``, matplotlib ``.png``).
    """
    target = Path(target)
    return target.with_name(f"{target.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp{suffix}")


def _check_target(target: Path) -> None:
    if target.is_dir():
        raise OutputError(f"cannot write {target}: it is an existing directory (name a file)")


@contextlib.contextmanager
def atomic_path(target: str | os.PathLike, suffix: str = "") -> Iterator[Path]:
    """Yields a temp path to write ``target``'s content to (by any library); renamed over ``target`` on success.

    The temp file is removed when the body raises; ``OSError`` comes back as ``OutputError`` naming ``target``.
    """
    target = Path(target)
    _check_target(target)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise output_error(target, err) from None
    tmp = temp_path(target, suffix)
    try:
        yield tmp
        _fsync(tmp)
        os.replace(tmp, target)
    except OSError as err:
        _remove(tmp)
        raise output_error(target, err) from None
    except BaseException:
        _remove(tmp)
        raise


def write_bytes(target: str | os.PathLike, data: bytes) -> Path:
    """Writes ``data`` to ``target`` atomically; returns ``target`` as a Path."""
    with atomic_path(target) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
    return Path(target)


def write_text(target: str | os.PathLike, text: str) -> Path:
    """Writes ``text`` (UTF-8) to ``target`` atomically; returns ``target`` as a Path."""
    return write_bytes(target, text.encode("utf-8"))


@contextlib.contextmanager
def atomic_dir(final: str | os.PathLike) -> Iterator[Path]:
    """Yields a fresh sibling directory to build ``final`` in; it is renamed to ``final`` when the body succeeds.

    ``final`` must not exist when the body ends (callers decide beforehand whether an old one is replaced).
    """
    final = Path(final)
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_partials(final)
        work = final.with_name(f"{final.name}{PARTIAL_TAG}{os.getpid()}-{uuid.uuid4().hex[:8]}")
        work.mkdir()
    except OSError as err:
        raise output_error(final, err) from None
    try:
        yield work
        os.rename(work, final)
    except OSError as err:
        shutil.rmtree(work, ignore_errors=True)
        if err.errno in (errno.EEXIST, errno.ENOTEMPTY):
            raise OutputError(f"cannot write {final}: another writer finished it first (it exists now)") from None
        raise output_error(final, err) from None
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise


def remove_stale_partials(final: str | os.PathLike) -> list[Path]:
    """Removes ``FINAL.partial-PID-*`` siblings whose writer (a process on this machine) is gone; returns them."""
    final = Path(final)
    removed = []
    if not final.parent.is_dir():
        return removed
    for candidate in final.parent.glob(f"{final.name}{PARTIAL_TAG}*"):
        pid_text = candidate.name[len(final.name) + len(PARTIAL_TAG):].split("-", 1)[0]
        if pid_text.isdigit() and not _alive(int(pid_text)):
            shutil.rmtree(candidate, ignore_errors=True)
            removed.append(candidate)
    return removed


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _fsync(path: Path) -> None:
    with open(path, "rb+") as f:
        os.fsync(f.fileno())


def _remove(path: Path) -> None:
    with contextlib.suppress(OSError):
        os.unlink(path)
