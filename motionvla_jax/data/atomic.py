"""Cache files written next to a dataset, atomically, by any number of processes at once."""

from __future__ import annotations

import os
import uuid
from pathlib import Path


def temp_path(target: Path, suffix: str = "") -> Path:
    """A temp name beside ``target`` unique to this writer (hosts of one job build the same cache together).

    ``suffix`` keeps an extension a writer insists on (``np.savez`` appends ``.npz`` otherwise).
    """
    return target.with_name(f"{target.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp{suffix}")
