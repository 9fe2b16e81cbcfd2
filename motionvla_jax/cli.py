"""`motionvla` command line: a thin shell over the package's functions.

Each room owns its command group in its own ``cli.py`` with a ``register(subparsers)`` function.
Only the group named on the command line is imported, and those modules import nothing heavy at
module level, so ``motionvla motion ...`` never pays for jax or transformers.
"""

from __future__ import annotations

import argparse
import importlib
import logging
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
# Commands of a later room shown in an earlier room's group (their ``register(commands)`` gets the group's
# subcommands): importing a Prismatic checkpoint writes a training run, which convert may not import.
GROUP_EXTENSIONS = {"convert": ("motionvla_jax.train.prismatic_cli",)}


class _UsageError(Exception):
    """A usage error found by one of the parsers (``parser``), handed up to the top-level ``parse_args``."""

    def __init__(self, parser: argparse.ArgumentParser, message: str):
        super().__init__(message)
        self.parser, self.message = parser, message


class _Parser(argparse.ArgumentParser):
    """argparse, with every usage error in one line (no usage block) and a mistyped flag named with its nearest
    known one (``unknown flag --stpes; did you mean --steps?``, instead of ``unrecognized arguments: --stpes 4``),
    also where argparse would first complain of the required flag it stands for. Subcommand parsers are made of the
    same class."""

    def parse_args(self, args=None, namespace=None):
        from motionvla_jax.cli_errors import unknown_flag_line

        args = sys.argv[1:] if args is None else list(args)
        try:
            namespace, extras = self.parse_known_args(args, namespace)
        except _UsageError as err:
            parser, line = err.parser, err.message
            known = _flags([parser])
            mistyped = [a for a in args if a.startswith("--") and not any(k.startswith(a.split("=", 1)[0])
                                                                        for k in known)]
            if mistyped:
                line = f"{unknown_flag_line(mistyped, known)} {line[:1].upper()}{line[1:]}"
        else:
            if not extras:
                return namespace
            chain = _chosen_parsers(self, namespace)
            parser, line = chain[-1], unknown_flag_line(extras, _flags(chain))
        parser.exit(2, f"{parser.prog}: error: {line} ({parser.prog} --help lists the flags)\n")

    def error(self, message: str):
        raise _UsageError(self, message)


def _flags(parsers) -> list[str]:
    return [s for p in parsers for a in p._actions for s in a.option_strings]


def _chosen_parsers(parser: argparse.ArgumentParser, namespace) -> list[argparse.ArgumentParser]:
    """``parser`` and the subcommand parsers the parsed ``namespace`` went through (motionvla -> demo)."""
    chain = [parser]
    while True:
        subs = next((a for a in chain[-1]._actions if isinstance(a, argparse._SubParsersAction)), None)
        chosen = getattr(namespace, subs.dest, None) if subs is not None else None
        if subs is None or chosen not in subs.choices:
            return chain
        chain.append(subs.choices[chosen])


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser for all groups, or for ``only`` (the group named on the command line)."""
    parser = _Parser(prog="motionvla", description=__doc__.splitlines()[0])
    groups = parser.add_subparsers(dest="group", required=True, metavar="{" + ",".join(GROUPS) + "}")
    for name, module in GROUPS.items():
        if only is None or name == only:
            commands = importlib.import_module(module).register(groups)
            for extension in GROUP_EXTENSIONS.get(name, ()):
                importlib.import_module(extension).register(commands)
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


# Library chatter a user cannot act on, silenced before a command imports the library; their warnings stay visible.
_QUIET_ENV = {"TRANSFORMERS_NO_ADVISORY_WARNINGS": "1"}  # "PyTorch was not found ...": only tokenizers are used
_QUIET_LOGGERS = ("absl", "orbax", "jax._src.xla_bridge", "grain")  # INFO lines (orbax's, "Unable to initialize
# backend 'tpu'", grain's setup): WARNING and above pass
_EXPECTED_WARNINGS = (  # orbax's remarks on the read-only managers that load a checkpoint for inference
    "Given directory is read only", "CheckpointManagerOptions.read_only=True")


class _DropExpected(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith(_EXPECTED_WARNINGS)


def quiet_libraries() -> None:
    """What ``main`` does first (idempotent): the environment switches and logger levels above."""
    for key, value in _QUIET_ENV.items():
        os.environ.setdefault(key, value)
    try:  # absl's logger must be absl's own class: import it before setting its level
        import absl.logging  # noqa: F401
    except ImportError:
        pass
    for name in _QUIET_LOGGERS:
        logger = logging.getLogger(name)
        if logger.level == logging.NOTSET:  # a level someone chose stays
            logger.setLevel(logging.WARNING)
        if not any(isinstance(f, _DropExpected) for f in logger.filters):
            logger.addFilter(_DropExpected())


def main(argv: list[str] | None = None) -> int:
    quiet_libraries()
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
