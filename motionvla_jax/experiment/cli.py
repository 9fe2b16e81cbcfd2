"""`motionvla experiment metaworld [--quick|--full|--ci|--config FILE] --out OUT`; `motionvla demo --out OUT`
(= --quick).

Imports nothing heavy at module level: jax, metaworld and the training room load when the command runs.
"""

from __future__ import annotations

import argparse
import os


def register(subparsers) -> None:
    parser = subparsers.add_parser("experiment", help="the paper's with/without-motion experiment in a simulator")
    commands = parser.add_subparsers(dest="command", required=True)
    mw = commands.add_parser("metaworld", help="Meta-World: data -> stage 1/2 training per arm -> closed-loop "
                                               "success table, plots and results.json")
    modes = mw.add_mutually_exclusive_group()
    for mode, text in (("quick", "a few minutes on 2 cores (default; what `motionvla demo` runs)"),
                       ("full", "the real measurement, about 2 hours on 2 cores"),
                       ("ci", "seconds of training: checks the whole path, numbers mean nothing")):
        modes.add_argument(f"--{mode}", dest="mode", action="store_const", const=mode, help=text)
    modes.add_argument("--config", metavar="FILE", help="an experiment file instead of a mode "
                                                       "(configs/experiment/metaworld-*.json or your own copy)")
    _common(mw)
    mw.set_defaults(func=run, mode="quick")


def register_demo(subparsers) -> None:
    parser = subparsers.add_parser("demo", help="the quick Meta-World experiment (README's main job): generate "
                                                "data, train the tiny model, evaluate, print the table")
    _common(parser)
    parser.set_defaults(func=run, mode="quick", command=None)


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="output directory (reused: a rerun resumes)")
    parser.add_argument("--steps", type=int, help="override the stage-2 steps (and stage-1 steps) of the mode")
    parser.add_argument("--stage1-steps", type=int, help="override the stage-1 steps only (after --steps)")
    parser.add_argument("--eval-episodes", type=int, help="override the closed-loop initial states per task")
    parser.add_argument("--max-steps", type=int, help="override the policy steps (10 Hz) per closed-loop episode")
    parser.add_argument("--target-episodes", type=int,
                        help="override the demonstrations per target task (stage 2's few)")
    parser.add_argument("--target-tasks", help="comma-separated target tasks (default: the mode's)")
    parser.add_argument("--arms", help="comma-separated arms to run (default: the mode's; action_only is required)")
    parser.add_argument("--state", action="store_true",
                        help="every arm also sees the hand state (proprio token); default: image + instruction only")
    sources = parser.add_mutually_exclusive_group()
    sources.add_argument("--discrepant", dest="sources", action="store_const", const="discrepant",
                         help="stage-1 sources from three simulated robots that disagree in control rate, units, "
                              "axes and gripper, each its own declared dataset (sim/robots.py)")
    sources.add_argument("--uniform", dest="sources", action="store_const", const="uniform",
                         help="stage-1 sources in the targets' one convention (metaworld_v3)")
    parser.add_argument("--seeds", type=int, help="training seeds of the seeded arms (default: the mode's)")
    parser.add_argument("--motion-drop-rate", type=float,
                        help="the motion_drop arm's share of stage-2 samples without the motion turn")
    parser.add_argument("--steer-episodes", type=int,
                        help="initial states per task for the motion-steering check (0: none)")
    parser.add_argument("--no-server", action="store_true", help="evaluate every arm in process (no websocket arm)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def config_from_args(args: argparse.Namespace):
    """The mode's preset (or ``--config FILE``) with the command line's overrides, validated (a bad value is one
    line naming it)."""
    from motionvla_jax.experiment import config as experiment

    config = experiment.load(args.config) if getattr(args, "config", None) else experiment.preset(args.mode)
    if args.steps:
        config = config.replace(stage1_steps=args.steps, stage2_steps=args.steps)
    if args.stage1_steps:
        config = config.replace(stage1_steps=args.stage1_steps)
    for flag, field in (("eval_episodes", "eval_episodes"), ("max_steps", "eval_max_steps"),
                        ("target_episodes", "target_episodes"), ("sources", "sources"), ("seeds", "seeds"),
                        ("motion_drop_rate", "motion_drop_rate"), ("steer_episodes", "steer_episodes")):
        if getattr(args, flag) is not None:
            config = config.replace(**{field: getattr(args, flag)})
    if args.target_tasks:
        config = config.replace(target_tasks=tuple(t.strip() for t in args.target_tasks.split(",") if t.strip()))
    if args.arms:
        arms = tuple(a.strip() for a in args.arms.split(",") if a.strip())
        server = config.server_arm if config.server_arm in arms else None
        config = config.replace(arms=arms, server_arm=server,
                                skip_motion_eval=tuple(a for a in config.skip_motion_eval if a in arms))
    if args.no_server:
        config = config.replace(server_arm=None)
    if args.state:
        config = config.replace(state=True)
    return config


def run(args: argparse.Namespace) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported
    from motionvla_jax import atomic

    try:
        atomic.ensure_dir(args.out)
    except atomic.OutputError as err:  # "--out results.json": a file where the run's directory must go
        raise ValueError(f"--out must be a directory: {err}") from None
    from motionvla_jax.experiment import metaworld

    metaworld.run(config_from_args(args), args.out, progress=not args.no_progress,
                  compile_cache=os.path.join(os.path.abspath(args.out), ".jax_cache"))
    return 0
