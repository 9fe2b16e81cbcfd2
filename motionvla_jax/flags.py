"""argparse ``type=`` callables for numeric command-line flags.

A value that cannot work (``--max-shard-mb 0`` or ``-1``, a negative seed, ``nan`` or ``inf``) is refused by the
parser itself, with one ``error: argument --FLAG: ...`` line naming the flag, before any work starts; the handlers
then only see values in range. A leaf module: it imports nothing of the package, so any room's ``cli.py`` may use it.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

SEED_LIMIT = 2**31  # seeds are drawn into int32 keys (jax) and PipelineConfig.seed's range


def bounded(kind: type, low: float, *, strict: bool = False, high: float | None = None) -> Callable[[str], float]:
    """A parser of ``kind`` (int or float) values ``>= low`` (``> low`` with ``strict``) and ``<= high``; floats
    must be finite."""
    if kind not in (int, float):
        raise TypeError(f"bounded: kind must be int or float, got {kind!r}")

    def parse(text: str):
        try:
            value = kind(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"expected {'an integer' if kind is int else 'a number'}, got "
                                             f"{text!r}") from None
        if kind is float and not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
        if value < low or (strict and value == low) or (high is not None and value > high):
            bound = f"{'>' if strict else '>='} {low}" + (f" and <= {high}" if high is not None else "")
            raise argparse.ArgumentTypeError(f"must be {bound}, got {text}")
        return value

    parse.__name__ = f"{kind.__name__} {'>' if strict else '>='} {low}"
    return parse


positive_int = bounded(int, 1)
non_negative_int = bounded(int, 0)
positive_float = bounded(float, 0, strict=True)
non_negative_float = bounded(float, 0)
seed = bounded(int, 0, high=SEED_LIMIT - 1)
