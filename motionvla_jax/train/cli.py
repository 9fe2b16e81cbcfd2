"""`motionvla train NAME|--config FILE --workdir DIR [...]`: run, resume, print or AOT-check a training run.

The run is a preset of ``train.presets`` (by name) or a run file (``--config configs/train/NAME.json``, or an
earlier run's ``WORKDIR/config.json``); tyro's preset-selection helper (``tyro.extras.overridable_config_cli``)
then overrides any field by its dotted path (``--optim.lr 1e-5``, ``--data.datasets jaco_play``,
``--model.llm.remat full``); a few everyday flags have short forms (``--data-dir``, ``--steps``,
``--mesh data=2,fsdp=2,tensor=2``, ``--log-every``, ``--save-every``). Nothing heavy is imported until the command
runs, so that ``--aot --devices N`` can size the host platform before jax starts.
"""

from __future__ import annotations

import argparse
import os
import sys

# short flag -> tyro's dotted flag
SHORTHANDS = {"--data-dir": "--data.data-dir", "--log-every": "--log.every", "--save-every": "--checkpoint.every",
              "--batch-size": "--batch-size", "--steps": "--steps", "--max-targets": "--max-targets"}


def _own_flags(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """This command's own flags (everything else is a tyro override)."""
    p.add_argument("--config", metavar="FILE", help="a run file instead of a preset name: configs/train/NAME.json "
                                                   "or an earlier run's WORKDIR/config.json (or that WORKDIR)")
    p.add_argument("--workdir", help="run directory: config.json, metrics.jsonl, tensorboard/, checkpoints/ "
                                     "(an existing one is resumed)")
    p.add_argument("--mesh", help="device mesh, e.g. data=2,fsdp=2,tensor=2 (one axis may be -1: all the rest)")
    p.add_argument("--list", action="store_true", help="print the preset names and exit")
    p.add_argument("--print-config", action="store_true", help="print the resolved config as JSON and exit")
    p.add_argument("--aot", action="store_true",
                   help="lower and compile the train step without allocating the model; print per-device memory "
                        "and FLOPs")
    p.add_argument("--devices", type=int, help="with --aot: number of devices of the abstract mesh (CPU host devices)")
    p.add_argument("--hardware", help="with --aot: the roofline on h100xN, a100xN or v5p-N, or several of the same "
                                      "chip count, comma-separated (train.roofline)")
    return p


def register(groups) -> None:
    p = groups.add_parser(
        "train", help="train a named preset (motion pretraining, finetuning, w/o motion) on one CPU or a pod",
        description=__doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Any TrainConfig field can follow as --dotted.path VALUE (see --print-config for the names).\n"
               "Examples:\n"
               "  motionvla train tiny-finetune-libero_spatial --data-dir D --workdir W\n"
               "  motionvla train --config configs/train/tiny-pretrain-oxe7.json --data-dir D --workdir W\n"
               "  motionvla train --config OLD_WORKDIR/config.json --optim.lr 1e-5 --data-dir D --workdir W2\n"
               "  motionvla train 3b-finetune-libero_spatial --aot --devices 8\n"
               "  motionvla train 0.5b-pretrain-oxe7 --print-config --mesh data=2,fsdp=4")
    p.add_argument("name", nargs="?", help="preset name, {size}-{stage}-{mixture} (see --list)")
    _own_flags(p)
    p.set_defaults(func=run, overrides=[])
    _pass_through(p)


def _pass_through(parser: argparse.ArgumentParser) -> None:
    """argparse would stop at the first override it does not know (``--optim.lr``); this group's arguments reach
    ``run`` as typed instead (``args.overrides``), where its own flags and the preset name are taken out. Only a
    bare ``--help`` (no preset, no run file) stays argparse's, which lists this command's own flags."""
    parse = parser.parse_known_args

    def parse_known_args(args=None, namespace=None):
        args = list(args or [])
        own, rest = _own_flags(argparse.ArgumentParser(add_help=False)).parse_known_args(args)
        names_a_run = bool(own.config or (rest and not rest[0].startswith("-")))
        if not names_a_run and any(a in ("-h", "--help") for a in rest):
            return parse(args, namespace)
        namespace, _ = parse([], namespace)
        namespace.overrides = args
        return namespace, []

    parser.parse_known_args = parse_known_args


def _set_host_devices(count: int) -> None:
    """Before jax starts: ``count`` CPU devices for an abstract mesh."""
    import sys

    if "jax" in sys.modules:
        import jax

        if jax.device_count() >= count:
            return
        raise ValueError(f"--devices {count}: jax already started with {jax.device_count()} devices")
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if "xla_force_host_platform_device_count" not in f]
    os.environ["XLA_FLAGS"] = " ".join(flags + [f"--xla_force_host_platform_device_count={count}"])
    os.environ.setdefault("JAX_PLATFORMS", "cpu")


def tyro_args(args: argparse.Namespace) -> list[str]:
    """The override list for tyro: this command's own flags taken out (into ``args``), the preset name too (the
    first word that is no flag's value, ``args.name``), short flags expanded and ``--mesh`` split into its axes."""
    rest = [a for a in args.overrides if a != "--"]
    own, rest = _own_flags(argparse.ArgumentParser(add_help=False)).parse_known_args(rest)
    for key, value in vars(own).items():
        if value not in (None, False):
            setattr(args, key, value)
    if rest and not rest[0].startswith("-") and not getattr(args, "name", None):
        args.name = rest.pop(0)
    out: list[str] = []
    for token in rest:
        flag, eq, value = token.partition("=")
        out.append(SHORTHANDS[flag] + (eq + value if eq else "") if flag in SHORTHANDS else token)
    if getattr(args, "mesh", None):
        from motionvla_jax.train.config import MeshConfig

        mesh = MeshConfig.parse(args.mesh)
        out += ["--mesh.data", str(mesh.data), "--mesh.fsdp", str(mesh.fsdp), "--mesh.model", str(mesh.model)]
    return out


def resolve(name: str | None, overrides: list[str], *, config_file: str | None = None):
    """The preset ``name`` (or the run in ``config_file``) with tyro overrides applied, validated by the config's
    own checks. tyro chooses the run among the registry's presets (``overridable_config_cli``, openpi's pattern);
    a bad flag or value is one ``ValueError`` line (``reject``); ``--help`` prints tyro's help as it is."""
    import tyro
    import tyro._errors

    from motionvla_jax.train import presets
    from motionvla_jax.train.config import TrainConfig

    if config_file is not None:
        base = TrainConfig.read(config_file)
        choices = {base.name: (f"the run in {config_file}", base)}
    else:
        if not name:
            raise ValueError("name a preset (motionvla train --list shows them) or a run file (--config FILE), "
                             "e.g. tiny-finetune-libero_spatial")
        base = presets.get(name)  # an unknown name: one line with the near matches
        choices = {n: (f"preset {n}", presets.get(n)) for n in presets.names()}
    if not overrides:
        return base
    try:
        with tyro._errors.on_parse_error(reject):
            return tyro.extras.overridable_config_cli(choices, prog="motionvla train", args=[base.name, *overrides],
                                                      description=f"overrides of {base.name}")
    except _Rejected as err:
        raise ValueError(f"{base.name}: {err}") from None


class _Rejected(ValueError):
    """tyro refused the overrides; the message is the one line the user sees."""


def reject(event) -> None:
    """The one error path of the overrides: tyro's parse-error event (``tyro._errors``, tyro pinned in
    pyproject) as one line naming the flag, raised instead of tyro's drawn box."""
    import tyro._errors as te

    argument = getattr(event, "argument", None)
    flag = argument.display_name() if argument is not None else None
    if isinstance(event, te.UnrecognizedArgs):
        from motionvla_jax.cli_errors import unknown_flag_line

        line = (unknown_flag_line(event.tokens, _known_flags())
                + " (motionvla train NAME --print-config shows the fields)")
    elif isinstance(event, te.InstantiationFailure):
        line = f"{flag}: {event.message}" if flag else event.message
    elif isinstance(event, te.InvalidChoice):
        line = f"{flag}: {event.value!r} is not one of {', '.join(event.choices)}"
    elif isinstance(event, te.BadValue):
        line = f"{flag}: " + ("missing value" if event.offending_value is None else
                               f"does not take the value {event.offending_value!r}")
    elif isinstance(event, te.MissingArgs):
        line = "missing " + ", ".join(a.arg.display_name() for a in event.missing_arguments)
    else:
        line = f"bad overrides ({type(event).__name__})"
    raise _Rejected(line)


def _known_flags() -> list[str]:
    """Every flag of this command, for the "did you mean" of a mistyped one: its own, the short forms and each
    TrainConfig field's dotted path."""
    from motionvla_jax.cli_errors import dotted_flags
    from motionvla_jax.train import presets

    own = [s for a in _own_flags(argparse.ArgumentParser(add_help=False))._actions for s in a.option_strings]
    return own + list(SHORTHANDS) + dotted_flags(presets.get(presets.names()[0]).to_dict())


def run(args: argparse.Namespace) -> int:
    import json
    import logging

    overrides = tyro_args(args)
    if args.list:
        from motionvla_jax.train import presets

        print("\n".join(presets.names()))
        # What --data-dir D must hold, per mixture (stderr: the names above stay pipe-able)
        print("--data-dir D holds the datasets of the preset's mixture (a tiny stand-in of each: motionvla data "
              "fixture NAME --data-dir D):", file=sys.stderr)
        for mixture, datasets in presets.MIXTURES.items():
            print(f"  {mixture}: {' '.join(datasets)}", file=sys.stderr)
        return 0
    if args.name and args.config:
        raise ValueError(f"name a preset ({args.name}) or a run file (--config {args.config}), not both")
    if args.aot and args.hardware and not args.devices:  # the hardware's chip count is the mesh
        from motionvla_jax.train.roofline import parse_hardware

        args.devices = parse_hardware(args.hardware.split(",")[0])[1]
    if args.aot:
        if not args.devices or args.devices < 1:
            raise ValueError("--aot needs --devices N (the size of the abstract mesh)")
        _set_host_devices(args.devices)
    config = resolve(args.name, overrides, config_file=args.config)
    if args.print_config:
        print(json.dumps(config.to_dict(), indent=2))
        return 0
    _quiet_logs()
    if args.aot:
        from motionvla_jax.train.aot import aot_check

        report = aot_check(config, args.devices)
        plans = [line for hardware in (args.hardware or "").split(",") if hardware for line in report.plan(hardware)]
        print("\n".join(report.lines() + plans))
        return 0
    if not args.workdir:
        raise ValueError("--workdir DIR is required (the run's config, metrics and checkpoints go there)")
    from motionvla_jax.parallel import distributed

    distributed.initialize(auto_detect=_cluster_detected())
    from motionvla_jax.train.loop import train

    result = train(config, args.workdir)
    log = logging.getLogger("motionvla_jax.train")
    if result.preempted:
        log.warning("stopped by SIGTERM at step %d; checkpoint saved; the same command resumes", result.step)
    else:
        log.info("done: step %d, metrics in %s (plot: motionvla plot metrics %s --out curves.png)", result.step,
                 result.metrics_path, result.workdir)
    return 0


def _cluster_detected() -> bool:
    """A multi-process launcher jax can join by itself: SLURM with several tasks, or a multi-worker TPU VM."""
    env = os.environ
    if int(env.get("SLURM_NTASKS", "1") or 1) > 1:
        return True
    return "," in env.get("TPU_WORKER_HOSTNAMES", "")


def _quiet_logs() -> None:
    import logging

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s",
                        datefmt="%H:%M:%S")
    try:
        from absl import logging as absl_logging

        absl_logging.set_verbosity(absl_logging.WARNING)
    except ImportError:
        pass
    for noisy in ("absl", "jax._src.xla_bridge", "orbax", "grain"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
