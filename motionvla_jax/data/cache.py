"""Keys and places of the caches the data room keeps beside a dataset (statistics, step index).

One rule for both: the key is a sha256 over everything that decides the cached content (each part NUL-separated),
and the file lives in the dataset's own directory when that is writable, else under the user's cache directory
(``$XDG_CACHE_HOME/motionvla``), so read-only releases still get cached.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path


def key(*parts: str) -> str:
    """Hex sha256 of ``parts`` (NUL-separated, so ``("ab", "c")`` and ``("a", "bc")`` differ)."""
    digest = hashlib.sha256()
    for part in parts:
        digest.update(part.encode())
        digest.update(b"\0")
    return digest.hexdigest()


def location(dataset_path: str | os.PathLike, filename: str, cache_dir: str | os.PathLike | None = None) -> Path:
    """``cache_dir/filename`` when given, else beside the dataset if writable, else the user cache directory."""
    if cache_dir is not None:
        return Path(cache_dir) / filename
    dataset_path = Path(dataset_path)
    if os.access(dataset_path, os.W_OK):
        return dataset_path / filename
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "motionvla" / filename
