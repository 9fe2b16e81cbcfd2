"""`motionvla sweep PATTERN --sizes 0.5b,1.5b,3b [--values PATH=V1,V2] --launcher slurm|tpu|local --root DIR`.

The same stage at several model sizes, and with ``--values PATH=V1,V2,...`` (repeatable: every combination) at
several values of any config field, one workdir per run (``ROOT/NAME`` or ``ROOT/NAME/PATH=V``), through one of the
launchers in ``launch/``; ``--slurm-args`` adds sbatch options (a CPU cluster: ``--gpus-per-node=0``).
``PATTERN`` is a preset name with ``{size}`` (``{size}-finetune-libero_spatial``) or a shell pattern
(``*-pretrain-oxe7``). Every run's config is resolved and validated before anything is submitted, so a typo fails
the whole sweep at once. ``--dry-run`` prints the commands instead of running them.
"""

from __future__ import annotations

import argparse
import itertools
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
    p.add_argument("--values", action="append", default=[], metavar="PATH=V1,V2",
                   help="sweep a config field too (repeatable: every combination), e.g. optim.lr=1e-5,3e-5")
    p.add_argument("--slurm-args", default="", help="slurm: more sbatch options, e.g. '--time=10 --gpus-per-node=0'")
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
        if key == "values":
            args.values = list(getattr(args, "values", None) or []) + list(value or [])
        elif getattr(args, key, None) in (None, False, inner.get_default(key)):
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


def value_grid(specs: list[str]) -> list[tuple[tuple[str, str], ...]]:
    """Every combination of ``PATH=V1,V2`` specs as ((path, value), ...) tuples; one empty tuple without specs."""
    axes = []
    for spec in specs:
        path, eq, values = spec.partition("=")
        choices = [v.strip() for v in values.split(",") if v.strip()]
        if not eq or not path.strip() or not choices:
            raise ValueError(f"--values {spec!r}: expected PATH=V1,V2,... (e.g. optim.lr=1e-5,3e-5)")
        path = path.strip().removeprefix("--")
        if any(path == other for other, _ in axes):
            raise ValueError(f"--values: {path} given twice")
        axes.append((path, choices))
    return [tuple(zip([p for p, _ in axes], combo)) for combo in itertools.product(*[c for _, c in axes])]


def run_dir(root: Path, name: str, point: tuple[tuple[str, str], ...]) -> Path:
    """``ROOT/NAME``, or ``ROOT/NAME/PATH=V[,PATH=V]`` for one point of a ``--values`` grid."""
    return root / name / ",".join(f"{p}={v}" for p, v in point) if point else root / name


def launch_command(name: str, workdir: Path, args: argparse.Namespace, overrides: list[str]) -> list[str]:
    train = ["train", name, "--workdir", str(workdir)]
    if args.data_dir:
        train += ["--data-dir", args.data_dir]
    train += overrides
    if args.launcher == "slurm":
        return ["sbatch", f"--job-name={name}", f"--nodes={args.nodes}", f"--output={workdir}/slurm-%j.out",
                *shlex.split(args.slurm_args or ""), str(LAUNCH_DIR / "slurm.sbatch"), *train]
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
        for point in value_grid(args.values):
            run_overrides = overrides + [token for path, value in point for token in (f"--{path}", value)]
            expanded = tyro_args(argparse.Namespace(overrides=run_overrides))
            resolve(name, expanded)  # validated now, before anything is submitted
            workdir = run_dir(root, name, point)
            commands.append((workdir, launch_command(name, workdir, args, run_overrides)))
    for workdir, command in commands:
        print(f"# {workdir}\n{shlex.join(command)}")
    if args.dry_run:
        return 0
    for workdir, command in commands:
        workdir.mkdir(parents=True, exist_ok=True)
        result = subprocess.run(command)
        if result.returncode:
            raise ValueError(f"sweep: launching {workdir} failed with exit code {result.returncode}")
    return 0
