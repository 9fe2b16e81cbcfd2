"""`motionvla train NAME --workdir DIR [...]`: run, resume, print or AOT-check a named training preset.

The preset comes from ``train.presets`` and any field can be overridden by its dotted path with tyro
(``--optim.lr 1e-5``, ``--data.datasets jaco_play``, ``--model.llm.remat full``); a few everyday flags have short
forms (``--data-dir``, ``--steps``, ``--mesh data=2,fsdp=2,tensor=2``, ``--log-every``, ``--save-every``).
Nothing heavy is imported until the command runs, so that ``--aot --devices N`` can size the host platform before
jax starts.
"""

from __future__ import annotations

import argparse
import contextlib
import os

# short flag -> tyro's dotted flag
SHORTHANDS = {"--data-dir": "--data.data-dir", "--log-every": "--log.every", "--save-every": "--checkpoint.every",
              "--batch-size": "--batch-size", "--steps": "--steps", "--max-targets": "--max-targets"}


def register(groups) -> None:
    p = groups.add_parser(
        "train", help="train a named preset (motion pretraining, finetuning, w/o motion) on one CPU or a pod",
        description=__doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Any TrainConfig field can follow as --dotted.path VALUE (see --print-config for the names).\n"
               "Examples:\n"
               "  motionvla train tiny-finetune-libero_spatial --data-dir D --workdir W\n"
               "  motionvla train tiny-pretrain-oxe7 --data.datasets jaco_play --data-dir D --workdir W\n"
               "  motionvla train 3b-finetune-libero_spatial --aot --devices 8\n"
               "  motionvla train 0.5b-pretrain-oxe7 --print-config --mesh data=2,fsdp=4")
    p.add_argument("name", nargs="?", help="preset name, {size}-{stage}-{mixture} (see --list)")
    p.add_argument("--workdir", help="run directory: config.json, metrics.jsonl, tensorboard/, checkpoints/ "
                                     "(an existing one is resumed)")
    p.add_argument("--mesh", help="device mesh, e.g. data=2,fsdp=2,tensor=2 (one axis may be -1: all the rest)")
    p.add_argument("--list", action="store_true", help="print the preset names and exit")
    p.add_argument("--print-config", action="store_true", help="print the resolved config as JSON and exit")
    p.add_argument("--aot", action="store_true",
                   help="lower and compile the train step without allocating the model; print per-device memory "
                        "and FLOPs")
    p.add_argument("--devices", type=int, help="with --aot: number of devices of the abstract mesh (CPU host devices)")
    p.add_argument("overrides", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    p.set_defaults(func=run)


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


def _own_flags() -> argparse.ArgumentParser:
    """This command's own flags, found anywhere among the overrides (argparse stops at the first unknown one)."""
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--workdir")
    p.add_argument("--mesh")
    p.add_argument("--list", action="store_true")
    p.add_argument("--print-config", action="store_true")
    p.add_argument("--aot", action="store_true")
    p.add_argument("--devices", type=int)
    return p


def tyro_args(args: argparse.Namespace) -> list[str]:
    """The override list for tyro: this command's own flags taken out (into ``args``), short flags expanded and
    ``--mesh`` split into its axes."""
    rest = [a for a in args.overrides if a != "--"]
    own, rest = _own_flags().parse_known_args(rest)
    for key, value in vars(own).items():
        if value not in (None, False):
            setattr(args, key, value)
    out: list[str] = []
    for token in rest:
        flag, eq, value = token.partition("=")
        out.append(SHORTHANDS[flag] + (eq + value if eq else "") if flag in SHORTHANDS else token)
    if getattr(args, "mesh", None):
        from motionvla_jax.train.config import MeshConfig

        mesh = MeshConfig.parse(args.mesh)
        out += ["--mesh.data", str(mesh.data), "--mesh.fsdp", str(mesh.fsdp), "--mesh.model", str(mesh.model)]
    return out


def resolve(name: str, overrides: list[str]):
    """The preset ``name`` with tyro overrides applied (validated by the config's own checks).

    tyro reports a bad flag in a drawn box on stderr and exits; that is turned into one line (a ``ValueError``
    the CLI prints) naming the flag. ``--help`` prints tyro's help as it is.
    """
    import io

    import tyro

    from motionvla_jax.train import presets
    from motionvla_jax.train.config import TrainConfig

    base = presets.get(name)
    if not overrides:
        return base
    buffer = io.StringIO()
    helping = any(a in ("-h", "--help") for a in overrides)
    try:
        with contextlib.redirect_stderr(buffer), contextlib.redirect_stdout(buffer), _console_width(None if helping
                                                                                                  else 10_000):
            return tyro.cli(TrainConfig, default=base, args=overrides, prog=f"motionvla train {name}",
                            description=f"overrides of preset {name}", console_outputs=True)
    except SystemExit as exit_:
        if not exit_.code:
            print(buffer.getvalue(), end="")
            raise
        raise ValueError(f"{name}: {_one_line(buffer.getvalue())}") from None


@contextlib.contextmanager
def _console_width(columns: int | None):
    """tyro's error box at ``columns`` wide, so a message is not wrapped mid-sentence before it is joined into one
    line (``COLUMNS``, which rich reads, restored afterwards); None leaves the terminal's width (for --help)."""
    old = os.environ.get("COLUMNS")
    if columns is not None:
        os.environ["COLUMNS"] = str(columns)
    try:
        yield
    finally:
        if columns is not None:
            if old is None:
                os.environ.pop("COLUMNS", None)
            else:
                os.environ["COLUMNS"] = old


def _one_line(text: str) -> str:
    """The message lines of tyro's error box, joined (frame characters, rules and help pointers dropped)."""
    keep = []
    for line in text.splitlines():
        line = line.strip().strip("│╭╮╰╯─ ").strip()
        if line and not line.startswith(("For full helptext", "Available subcommands", "data.motion-config")) \
                and set(line) - set("─━-"):
            keep.append(line)
    return "; ".join(keep) or "bad override"


def run(args: argparse.Namespace) -> int:
    import json
    import logging

    overrides = tyro_args(args)
    if args.list:
        from motionvla_jax.train import presets

        print("\n".join(presets.names()))
        return 0
    if not args.name:
        raise ValueError("name a preset (motionvla train --list shows them), e.g. tiny-finetune-libero_spatial")
    if args.aot:
        if not args.devices or args.devices < 1:
            raise ValueError("--aot needs --devices N (the size of the abstract mesh)")
        _set_host_devices(args.devices)
    config = resolve(args.name, overrides)
    if args.print_config:
        print(json.dumps(config.to_dict(), indent=2))
        return 0
    _quiet_logs()
    if args.aot:
        from motionvla_jax.train.aot import aot_check

        print("\n".join(aot_check(config, args.devices).lines()))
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
