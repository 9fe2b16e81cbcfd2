"""`motionvla` command line: a thin shell over the package's functions.

Each room owns its command group in its own ``cli.py`` with a ``register(subparsers)`` function.
Only the group named on the command line is imported, and those modules import nothing heavy at
module level, so ``motionvla motion ...`` never pays for jax or transformers.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# command group -> module that registers it
GROUPS = {
    "motion": "motionvla_jax.motion.cli",
    "data": "motionvla_jax.data.cli",
    "convert": "motionvla_jax.convert.cli",
}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser for all groups, or for ``only`` (the group named on the command line)."""
    parser = argparse.ArgumentParser(prog="motionvla", description=__doc__.splitlines()[0])
    groups = parser.add_subparsers(dest="group", required=True, metavar="{" + ",".join(GROUPS) + "}")
    for name, module in GROUPS.items():
        if only is None or name == only:
            importlib.import_module(module).register(groups)
        else:
            groups.add_parser(name, help=f"see `motionvla {name} --help`")
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    only = argv[0] if argv and argv[0] in GROUPS else None
    parser = build_parser(only)
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError, FileExistsError, KeyError) as err:
        # Bad input gets one clear line, not a traceback; the message names the file/episode/step/field.
        print(f"motionvla {args.group}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
