"""`motionvla sim ...`: generate scripted-expert RLDS data in Meta-World and evaluate a policy in closed loop.

Imports nothing heavy at module level (metaworld, mujoco, jax load when a command runs).
"""

from __future__ import annotations

import argparse
import json
import sys

_DEFAULT_TASKS = "reach-v3,drawer-close-v3,button-press-topdown-v3"


def _tasks(text: str) -> tuple[str, ...]:
    return tuple(t.strip() for t in text.split(",") if t.strip())


def register(subparsers) -> None:
    parser = subparsers.add_parser("sim", help="simulated data generation and closed-loop evaluation (Meta-World)")
    commands = parser.add_subparsers(dest="command", required=True)

    gen = commands.add_parser("generate", help="scripted-expert demonstrations -> an RLDS dataset")
    gen_sims = gen.add_subparsers(dest="simulator", required=True)
    mw = gen_sims.add_parser("metaworld", help="Meta-World v3 scripted experts -> DIR/metaworld_v3/1.0.0 (tfds)",
                             description="Runs Meta-World's scripted experts (MuJoCo offscreen, EGL), keeps the "
                                         "successful episodes and writes a real RLDS dataset (array_record) at "
                                         "10 Hz. Resumable: rerun the same command after an interruption.")
    mw.add_argument("--tasks", type=_tasks, default=_tasks(_DEFAULT_TASKS),
                    help=f"comma-separated Meta-World v3 task names (default {_DEFAULT_TASKS}); "
                         "see motionvla_jax/sim/metaworld_env.py TASKS")
    mw.add_argument("--episodes", type=int, default=10, help="successful episodes per task (default 10)")
    mw.add_argument("--image-size", type=int, default=128, help="square image size in px (default 128)")
    mw.add_argument("--out", required=True, help="data dir; the dataset lands at OUT/metaworld_v3/1.0.0")
    mw.add_argument("--seed", type=int, default=0, help="first Meta-World MT1 seed of the initial states (default 0)")
    mw.add_argument("--camera", default=None, help="a Meta-World camera name (flipped upright) instead of the "
                                                   "default free camera that frames the table")
    mw.add_argument("--robot", default=None,
                    help="record as one of the simulated robots of sim/robots.py (mw_robot_slow_cm, "
                         "mw_robot_fast_vel, mw_robot_m_left: other rate, units, axes, gripper), written as "
                         "OUT/NAME/1.0.0 with its motionvla_dataset.json declaration (default: metaworld_v3)")
    mw.add_argument("--overwrite", action="store_true", help="replace a dataset made by a different request")
    mw.add_argument("--no-progress", action="store_true", help="no progress bar")
    mw.set_defaults(func=run_generate)

    ev = commands.add_parser("evaluate", help="closed-loop success of a policy checkpoint in Meta-World")
    ev.add_argument("checkpoint", help="training workdir or checkpoint step dir (motionvla_jax.policy)")
    ev.add_argument("--tasks", type=_tasks, default=_tasks(_DEFAULT_TASKS), help="comma-separated task names")
    ev.add_argument("--episodes", type=int, default=10, help="initial states per task (default 10)")
    ev.add_argument("--image-size", type=int, default=128, help="rendered size before the policy's resize")
    ev.add_argument("--seed", type=int, default=None, help="first MT1 seed of the evaluation initial states "
                                                           "(default: the fixed evaluation block)")
    ev.add_argument("--max-steps", type=int, default=None, help="policy steps per episode (default 500/8)")
    ev.add_argument("--out", help="write the results JSON here")
    ev.set_defaults(func=run_evaluate)


def run_generate(args: argparse.Namespace) -> int:
    from motionvla_jax import atomic
    from motionvla_jax.sim import robots
    from motionvla_jax.sim.generate import GenerateConfig, generate
    from motionvla_jax.sim.metaworld_env import CameraConfig

    try:
        atomic.ensure_dir(args.out)
    except atomic.OutputError as err:  # the data dir is named, not a file
        raise ValueError(f"--out must be a directory: {err}") from None

    camera = CameraConfig(name=args.camera) if args.camera else CameraConfig()
    robot = robots.by_name(args.robot) if args.robot else robots.STANDARD
    config = GenerateConfig(tasks=args.tasks, episodes=args.episodes, out=args.out, image_size=args.image_size,
                            seed=args.seed, camera=camera, overwrite=args.overwrite, robot=robot)
    result = generate(config, progress=not args.no_progress)
    failed = sum(result.failures.values())
    print(f"wrote {result.path}: {sum(result.episodes.values())} episodes, {result.steps} steps at "
          f"{robot.control_hz:g} Hz ({failed} expert failures skipped)", file=sys.stderr)
    return 0


def run_evaluate(args: argparse.Namespace) -> int:
    from motionvla_jax.sim import evaluate as ev
    from motionvla_jax.sim import metaworld_env as mwe

    policy = ev.load_policy(args.checkpoint)
    config = ev.EvalConfig(tasks=args.tasks, episodes=args.episodes, image_size=args.image_size,
                           seed=mwe.EVAL_SEED if args.seed is None else args.seed,
                           max_steps=args.max_steps or ev.DEFAULT_MAX_STEPS)
    result = ev.evaluate(policy, config)
    text = json.dumps(result.table(), indent=2)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    print(text)
    return 0
