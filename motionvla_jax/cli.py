"""`motionvla` command line: a thin shell over the package's functions.

Each room owns its command group in its own ``cli.py`` with a ``register(subparsers)`` function.
Only the group named on the command line is imported, and those modules import nothing heavy at
module level, so ``motionvla motion ...`` never pays for jax or transformers.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import warnings

# command group -> module that registers it
GROUPS = {
    "motion": "motionvla_jax.motion.cli",
    "data": "motionvla_jax.data.cli",
    "convert": "motionvla_jax.convert.cli",
    "eval": "motionvla_jax.eval.cli",
    "train": "motionvla_jax.train.cli",
    "sweep": "motionvla_jax.train.sweep",
    "plot": "motionvla_jax.train.plot",
    "sim": "motionvla_jax.sim.cli",
    "experiment": "motionvla_jax.experiment.cli",
    "demo": "motionvla_jax.experiment.demo_cli",
    "serve": "motionvla_jax.policy.cli",
    "analyze": "motionvla_jax.analysis.cli",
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


# Library exceptions that mean "this input or output is bad", by class name (importing their modules here would
# make `motionvla --help` slow): their messages are printed as one line like our own ValueErrors.
_INPUT_ERROR_NAMES = {"BadZipFile", "SafetensorError", "HeaderTooLarge", "JSONDecodeError", "DecodeError"}


def error_line(err: BaseException) -> str | None:
    """The one line the user sees for ``err``, or None for an exception that is a bug in this program.

    Messages of our own errors name the file, dataset, episode, step and field. ``OSError`` gets its path (a full
    disk or a read-only directory names the file it could not write); ``KeyError`` loses its quotes.
    """
    if isinstance(err, KeyError):
        return str(err.args[0]) if err.args else "missing key"
    if isinstance(err, OSError):
        text = str(err)
        if err.filename is not None and os.fspath(err.filename) not in text:
            text = f"{err.filename}: {err.strerror or text}"
        elif err.filename is not None and err.strerror and text.startswith("["):
            # "[Errno 13] Permission denied: 'x'" -> "x: Permission denied"
            text = f"{err.filename}: {err.strerror}" + (f" -> {err.filename2}" if err.filename2 else "")
        return text
    if isinstance(err, (ValueError, EOFError)) or type(err).__name__ in _INPUT_ERROR_NAMES:
        return str(err) or type(err).__name__
    return None


def _one_line_warnings(prefix: str):
    """A ``warnings.showwarning`` that prints our own warnings (a cast, a fallback) as one line, without the
    source line Python adds; other warnings go to the one it replaces."""
    previous = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        if category.__module__.startswith("motionvla_jax"):
            print(f"{prefix}: warning: {message}", file=file or sys.stderr)
        else:
            previous(message, category, filename, lineno, file, line)

    return show


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    only = argv[0] if argv and argv[0] in GROUPS else None
    parser = build_parser(only)
    args = parser.parse_args(argv)
    prefix = f"motionvla {args.group}" + (f" {args.command}" if getattr(args, "command", None) else "")
    previous, warnings.showwarning = warnings.showwarning, _one_line_warnings(prefix)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print(f"{prefix}: interrupted", file=sys.stderr)
        return 130
    except Exception as err:  # one line for the user, never a traceback (MOTIONVLA_TRACEBACK=1 shows it)
        if os.environ.get("MOTIONVLA_TRACEBACK"):
            raise
        line = error_line(err)
        if line is None:
            print(f"{prefix}: internal error: {type(err).__name__}: {err} (set MOTIONVLA_TRACEBACK=1 for the "
                  "traceback and please report it)", file=sys.stderr)
            return 1
        print(f"{prefix}: error: {' '.join(line.split())}", file=sys.stderr)
        return 2
    finally:
        warnings.showwarning = previous


if __name__ == "__main__":
    raise SystemExit(main())
