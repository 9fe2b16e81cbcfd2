"""`motionvla sweep PATTERN --sizes 0.5b,1.5b,3b --launcher slurm|tpu|local --root DIR [--dry-run]`.

The same stage at several model sizes, one workdir per run (``ROOT/NAME``), through one of the launchers in
``launch/``. ``PATTERN`` is a preset name with ``{size}`` (``{size}-finetune-libero_spatial``) or a shell pattern
(``*-pretrain-oxe7``). Every run's config is resolved and validated before anything is submitted, so a typo fails
the whole sweep at once. ``--dry-run`` prints the commands instead of running them.
"""

from __future__ import annotations

import argparse
import shlex
import subprocess
import sys
from pathlib import Path

LAUNCH_DIR = Path(__file__).resolve().parents[2] / "launch"
LAUNCHERS = ("slurm", "tpu", "local")


def _add_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sizes", default="0.5b,1.5b,3b", help="comma-separated model sizes (default 0.5b,1.5b,3b)")
    p.add_argument("--launcher", choices=LAUNCHERS, default="local", help="how each run starts (default local)")
    p.add_argument("--root", help="parent directory of the runs' workdirs (ROOT/NAME); required")
    p.add_argument("--data-dir", help="the RLDS data directory, passed to every run")
    p.add_argument("--nodes", type=int, default=1, help="slurm: nodes per run (default 1)")
    p.add_argument("--processes", type=int, default=1, help="local: processes per run (default 1)")
    p.add_argument("--tpu", help="tpu: the TPU VM name")
    p.add_argument("--zone", help="tpu: the TPU VM zone")
    p.add_argument("--dry-run", action="store_true", help="print the launch commands, submit nothing")


def register(groups) -> None:
    p = groups.add_parser("sweep", help="launch one stage at several model sizes (SLURM, TPU pod or local)",
                          description=__doc__.splitlines()[0],
                          epilog="Any other --dotted.path VALUE is a TrainConfig override passed to every run.")
    p.add_argument("pattern", help="preset name with {size}, or a shell pattern such as '*-finetune-libero_spatial'")
    _add_flags(p)
    p.add_argument("overrides", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    p.set_defaults(func=run)


def _parse(args: argparse.Namespace) -> tuple[argparse.Namespace, list[str]]:
    """The sweep's own flags wherever they stand (argparse hands everything after the pattern to ``overrides``)."""
    inner = argparse.ArgumentParser(prog="motionvla sweep", add_help=False)
    _add_flags(inner)
    own, rest = inner.parse_known_args([a for a in args.overrides if a != "--"])
    for key, value in vars(own).items():
        if getattr(args, key, None) in (None, False, inner.get_default(key)):
            setattr(args, key, value)
    if not args.root:
        raise ValueError("sweep: --root DIR is required (each run's workdir is ROOT/NAME)")
    return args, rest


def run_names(pattern: str, sizes: list[str]) -> list[str]:
    from motionvla_jax.train import presets

    unknown = sorted(set(sizes) - set(presets.SIZES))
    if unknown:
        raise ValueError(f"--sizes: unknown size(s) {unknown}; choose from {list(presets.SIZES)}")
    if "{size}" in pattern:
        names = [pattern.format(size=size) for size in sizes]
        for name in names:
            presets.get(name)  # one clear line for a name that does not exist
        return names
    names = [n for n in presets.matching(pattern) if n.split("-", 1)[0] in sizes]
    if not names:
        raise ValueError(f"no preset matches {pattern!r} at sizes {sizes} (motionvla train --list shows them)")
    return names


def launch_command(name: str, workdir: Path, args: argparse.Namespace, overrides: list[str]) -> list[str]:
    train = ["train", name, "--workdir", str(workdir)]
    if args.data_dir:
        train += ["--data-dir", args.data_dir]
    train += overrides
    if args.launcher == "slurm":
        return ["sbatch", f"--job-name={name}", f"--nodes={args.nodes}", f"--output={workdir}/slurm-%j.out",
                str(LAUNCH_DIR / "slurm.sbatch"), *train]
    if args.launcher == "tpu":
        if not args.tpu or not args.zone:
            raise ValueError("--launcher tpu needs --tpu NAME and --zone ZONE")
        return [str(LAUNCH_DIR / "tpu_pod.sh"), "--tpu", args.tpu, "--zone", args.zone, "--", *train]
    return [str(LAUNCH_DIR / "local_multihost.sh"), str(args.processes), "--", sys.executable, "-m",
            "motionvla_jax.cli", *train]


def run(args: argparse.Namespace) -> int:
    from motionvla_jax.train.cli import resolve, tyro_args

    args, overrides = _parse(args)
    names = run_names(args.pattern, [s.strip() for s in args.sizes.split(",") if s.strip()])
    root = Path(args.root)
    commands = []
    for name in names:
        expanded = tyro_args(argparse.Namespace(overrides=overrides))
        config = resolve(name, expanded)  # validated now, before anything is submitted
        commands.append((config.name, launch_command(name, root / name, args, overrides)))
    for name, command in commands:
        print(f"# {name}\n{shlex.join(command)}")
    if args.dry_run:
        return 0
    for name, command in commands:
        (root / name).mkdir(parents=True, exist_ok=True)
        result = subprocess.run(command)
        if result.returncode:
            raise ValueError(f"sweep: launching {name} failed with exit code {result.returncode}")
    return 0
