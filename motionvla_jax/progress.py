"""The one progress bar of every long job (indexing, statistics, conversion, labelling): tqdm, on stderr.

A leaf module any room may import (it imports nothing of the package). ``every_s`` is tqdm's ``mininterval``: a
bar redraws at most that often, and once at the end, so a log file gets a few lines rather than thousands.
"""

from __future__ import annotations

import sys


def progress(total: int, desc: str, *, every_s: float = 1.0, stream=None, unit: str = "it", disable: bool = False):
    """A tqdm bar over ``total`` items; ``.update(n)`` as work is done, ``.close()`` (or use it as a context)."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, mininterval=every_s, file=stream if stream is not None else
                sys.stderr, disable=disable, dynamic_ncols=True, leave=True)
