"""`motionvla motion label | plot | demo`: motion labels of episode files from the command line."""

from __future__ import annotations

import argparse

DEMO_ASSET = "metaworld_sample.npz"


def register(subparsers) -> None:
    parser = subparsers.add_parser("motion", help="motion-language labels of robot episodes")
    commands = parser.add_subparsers(dest="command", required=True)

    lab = commands.add_parser("label", help="label every step of an episode file, one JSON line per step")
    _add_input(lab)
    lab.add_argument("--method", choices=("adaptive", "fixed"), default="adaptive",
                     help="adaptive labeler (default, the paper's) or the ECoT-style fixed-threshold baseline")
    lab.add_argument("--threshold", type=float, default=None,
                     help="the fixed method's threshold in the input's units (default 0.03, ECoT's)")
    lab.add_argument("--out", required=True, help="output .jsonl, one line per step (written atomically)")
    lab.set_defaults(func=_label)

    plot = commands.add_parser("plot", help="plot one episode with adaptive and fixed labels")
    _add_input(plot)
    plot.add_argument("--episode", type=int, default=0,
                      help="which episode of the file to plot, counted from 0 (default 0)")
    plot.add_argument("--threshold", type=float, default=None, help="the fixed method's threshold")
    plot.add_argument("--out", required=True,
                      help="output image: FILE.png (or .pdf/.svg; no suffix gets .png), or an existing directory "
                           "(or a path ending in /) to write DIR/episode_NNN.png")
    plot.set_defaults(func=_plot)

    demo = commands.add_parser("demo", help="label the built-in Meta-World sample and plot a few episodes")
    demo.add_argument("--out", default="out/motion_demo", help="output folder (default out/motion_demo)")
    demo.add_argument("--plots", type=int, default=3, help="plot the first N episodes (default 3)")
    demo.set_defaults(func=_demo)


def _add_input(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", help=".npz with actions [N, 7] and optional episode_ends, fps")
    parser.add_argument("--fps", type=float, default=None, help="control frequency in Hz (default: the npz's fps)")
    parser.add_argument("--stats", default=None,
                        help="the dataset's statistics JSON ({q01, q99} or OpenVLA's dataset_statistics.json); "
                             "without it q01/q99 come from the input file itself, with a warning: on real data "
                             "pass the dataset's statistics")
    parser.add_argument("--stats-key", default=None, help="dataset name inside an OpenVLA dataset_statistics.json")
    parser.add_argument("--signal", choices=("actions", "states"), default="actions",
                        help="what to label: the actions (default), or the realized end-effector path: the npz then "
                             "holds eef_pos [N, 3] (metres, base frame) and optionally eef_euler [N, 3] (radians; "
                             "without it rotation words come from the actions); --stats must then be the statistics "
                             "of that signal")


def _inputs(args):
    """(episodes, fps, q01, q99) of the parsed input arguments."""
    from motionvla_jax.motion.episodes import load_episode_file, load_stats
    from motionvla_jax.motion.errors import MotionInputError
    from motionvla_jax.motion.labeler import check_fps
    from motionvla_jax.motion.normalize import action_stats

    episodes = load_episode_file(args.input, signal=getattr(args, "signal", "actions"))
    if args.fps is None and episodes.fps is None:
        raise MotionInputError(f"{args.input}: no 'fps' field in the file; pass --fps")
    fps = check_fps(args.fps if args.fps is not None else episodes.fps, "--fps")
    if args.stats:
        q01, q99 = load_stats(args.stats, args.stats_key)
    else:
        q01, q99 = action_stats(episodes.actions)
        warn(f"no --stats: q01/q99 are computed from {args.input} itself; an action channel that holds only noise "
             "then spans the whole range and can be labelled as motion. On real data pass the dataset's "
             "statistics (motionvla data stats NAME --out dataset_statistics.json)")
    return episodes, fps, q01, q99


def warn(message: str) -> None:
    """One warning line on stderr (the CLI's convention, beside its one error line)."""
    import sys

    print(f"motionvla motion: warning: {message}", file=sys.stderr)


IMAGE_SUFFIXES = (".png", ".pdf", ".svg")


def plot_target(out: str, episode: int) -> "Path":
    """Where `motion plot --out OUT` writes: OUT if it names an image file, OUT.png without a suffix,
    OUT/episode_NNN.png for an existing directory or a path ending in a separator."""
    import os
    from pathlib import Path

    from motionvla_jax.motion.errors import MotionInputError

    path = Path(out)
    if out.endswith((os.sep, "/")) or path.is_dir():
        return path / f"episode_{episode:03d}.png"
    if not path.suffix:
        return path.with_name(path.name + ".png")
    if path.suffix.lower() not in IMAGE_SUFFIXES:
        raise MotionInputError(f"--out {out}: unsupported image type {path.suffix!r} "
                               f"(use {', '.join(IMAGE_SUFFIXES)} or a directory)")
    return path


def _adaptive_config(args):
    """The adaptive labeler's defaults for the input signal: the physical-unit state preset for an eef path."""
    from motionvla_jax.motion.config import default_config

    if getattr(args, "signal", "actions") != "states":
        return default_config("actions")
    import numpy as np

    with np.load(args.input) as data:  # keys only; the arrays were read and checked by load_episode_file
        euler = "eef_euler" in data.files
    return default_config("states", euler=euler)


def _fixed_config(threshold):
    from motionvla_jax.motion.config import FixedConfig

    return FixedConfig() if threshold is None else FixedConfig(threshold=threshold)


def _print_summary(codes, stream) -> None:
    from motionvla_jax.motion.segments import summary_of_codes

    summary = summary_of_codes(codes)
    segs = summary["segments_per_episode"]
    print(f"{summary['episodes']} episodes, {summary['steps']} steps, {sum(segs)} segments "
          f"({sum(segs) / max(len(segs), 1):.1f} per episode, min {min(segs)}, max {max(segs)}), "
          f"mean segment length {summary['mean_segment_length']:.1f} steps", file=stream)
    print("label histogram (steps):", file=stream)
    for text, count in summary["histogram"].items():
        print(f"  {count:>8}  {100 * count / summary['steps']:5.1f}%  {text}", file=stream)


def _label(args) -> int:
    import sys

    from motionvla_jax.motion.episodes import label_file, write_labels

    episodes, fps, q01, q99 = _inputs(args)
    config = _fixed_config(args.threshold) if args.method == "fixed" else _adaptive_config(args)
    if args.method == "adaptive" and args.threshold is not None:
        raise ValueError("--threshold is the fixed method's threshold; use it with --method fixed")
    codes = label_file(episodes, fps, q01, q99, method=args.method, config=config)
    lines = write_labels(args.out, codes)
    _print_summary(codes, sys.stderr)
    print(f"wrote {lines} labels to {args.out}", file=sys.stderr)
    return 0


def _plot_one(episodes, i: int, fps: float, q01, q99, threshold, out, config=None):
    from motionvla_jax.motion.labeler import label
    from motionvla_jax.motion.plot import plot_episode

    actions = episodes.episode(i)
    adaptive = label(actions, fps, q01, q99, config=config, source=episodes.source, episode=i)
    fixed_cfg = _fixed_config(threshold)
    fixed = label(actions, fps, method="fixed", config=fixed_cfg, source=episodes.source, episode=i)
    title = f"{episodes.source}, episode {i}, {len(actions)} steps at {fps:g} Hz"
    if episodes.instructions:
        title += f": {episodes.instructions[i]!r}"
    return plot_episode(actions, fps, [("adaptive", adaptive), (f"fixed (θ = {fixed_cfg.threshold:g})", fixed)], out,
                        title)


def _plot(args) -> int:
    import sys

    episodes, fps, q01, q99 = _inputs(args)
    episodes.episode(args.episode)  # a missing episode is refused before anything is computed
    written = _plot_one(episodes, args.episode, fps, q01, q99, args.threshold, plot_target(args.out, args.episode),
                        _adaptive_config(args))
    print(f"wrote {written}", file=sys.stderr)
    return 0


def _demo(args) -> int:
    import importlib.resources
    from pathlib import Path

    from motionvla_jax.motion.episodes import label_file, load_episode_file, write_labels
    from motionvla_jax.motion.normalize import action_stats

    asset = importlib.resources.files("motionvla_jax").joinpath("assets", DEMO_ASSET)
    with importlib.resources.as_file(asset) as path:
        if not path.is_file():
            raise FileNotFoundError(f"{path}: the built-in sample is missing (see scripts/make_metaworld_sample.py)")
        episodes = load_episode_file(path)
    out = Path(args.out)
    fps = episodes.fps if episodes.fps is not None else 80.0
    q01, q99 = action_stats(episodes.actions)
    codes = label_file(episodes, fps, q01, q99)
    lines = write_labels(out / "labels.jsonl", codes)
    print(f"labelled the built-in Meta-World sample: {len(codes)} episodes at {fps:g} Hz")
    _print_summary(codes, __import__("sys").stdout)
    print(f"labels: {out / 'labels.jsonl'} ({lines} lines)")
    for i in range(min(args.plots, len(codes))):
        png = out / f"episode_{i:03d}.png"
        _plot_one(episodes, i, fps, q01, q99, None, png)
        print(f"plot:   {png}")
    return 0
