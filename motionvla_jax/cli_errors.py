"""One line for command-line tokens a parser does not know: ``unknown flag --stpes; did you mean --steps?``.

Both parsers of the command line use it: argparse for the command groups (``motionvla_jax.cli``) and tyro for the
training overrides (``train.cli``), so a mistyped flag reads the same everywhere. A leaf module: it imports nothing
of the package.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable, Mapping, Sequence


def unknown_flag_line(tokens: Sequence[str], known: Iterable[str]) -> str:
    """The line for ``tokens`` a parser left over (``["--stpes", "4"]``): each unknown flag named once, with the
    closest of the ``known`` flags where one is close; the values after a flag (the ``4``) are not named. Tokens
    holding no flag at all are "unexpected arguments"."""
    known = sorted(set(known))
    flags = [t.split("=", 1)[0] for t in tokens if t.startswith("-") and t not in ("-", "--")]
    if not flags:
        return f"unexpected argument{'s' if len(tokens) > 1 else ''} {' '.join(tokens)}"
    parts = []
    for flag in dict.fromkeys(flags):
        guess = difflib.get_close_matches(flag, known, n=1, cutoff=0.6)
        parts.append(f"unknown flag {flag}" + (f"; did you mean {guess[0]}?" if guess else ""))
    return "; ".join(parts)


def dotted_flags(tree: Mapping, prefix: str = "--") -> list[str]:
    """The flags tyro makes of a nested config dict (``{"optim": {"lr": ...}}`` -> ``--optim.lr``; underscores
    become hyphens), leaves and nested groups both."""
    out = []
    for key, value in tree.items():
        flag = prefix + str(key).replace("_", "-")
        out.append(flag)
        if isinstance(value, Mapping):
            out.extend(dotted_flags(value, flag + "."))
    return out
