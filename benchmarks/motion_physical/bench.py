"""Scoring labelers on the physical benchmark (trajectories.npz from generate.py): per source and overall.

Scores (shared/docs/MOTION_LABEL_GUIDE.md, "How a labeler is scored"): step exact match over all parts; per part
(move = x, y and z together; tilt; rotate; gripper); exact within a +-0.1 s boundary tolerance; exact on the steps
whose true label is not `stop`; over-segmentation (predicted / annotated segments).

Each source is one "dataset": its q01/q99 come from its own episodes of the split, and the fixed baseline's
threshold is tuned on the scored split itself (grid search, best exact match), as the paper tuned it per dataset.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from motionvla_jax.motion import (AdaptiveConfig, FixedConfig, action_stats, default_config, label_batch,
                                  state_signal)
from motionvla_jax.motion.segments import segment_bounds

HERE = Path(__file__).resolve().parent
DATA = HERE / "trajectories.npz"
MODEL_TELEOP = ("phone", "spacemouse", "keyboard", "contact")  # the operator models
HUMAN = ("human", "bimanual")  # human-like teleop (operators.HumanOperator, BimanualOperator)
TELEOP = MODEL_TELEOP + HUMAN
# The labeler's inputs: the commands, the realized path with its orientation, and the path without it (rotation
# then from the commands, as for a dataset that records positions only).
SIGNALS = ("actions", "states", "states-no-euler")
# Rows of the table: (name, sources pooled)
GROUPS = (("human-like teleop", HUMAN), ("model teleop", MODEL_TELEOP), ("scripted experts", ("metaworld",)))
FIXED_GRID = np.logspace(-2.5, 1, 36)  # θ relative to threshold_unit()
BASELINE_GRIPPER = 0.5


@dataclass
class Source:
    name: str
    fps: float
    actions: list[np.ndarray]
    eef_pos: list[np.ndarray]
    eef_euler: list[np.ndarray] | None
    truth: list[np.ndarray]

    def signal(self, kind: str) -> list[np.ndarray]:
        if kind == "actions":
            return [a.astype(np.float32) for a in self.actions]
        eulers = self.eef_euler if self.eef_euler is not None and kind == "states" else [None] * len(self.actions)
        return [state_signal(p, a, e) for p, a, e in zip(self.eef_pos, self.actions, eulers)]


def euler_xyz(quat: np.ndarray) -> np.ndarray:
    """Extrinsic-xyz euler angles (roll, pitch, yaw) of quaternions (x, y, z, w): what datasets record."""
    x, y, z, w = (quat[:, i].astype(np.float64) for i in range(4))
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1, 1))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], 1)


def load(split: str, path: Path = DATA) -> dict[str, Source]:
    d = np.load(path)
    ends = d["episode_ends"]
    starts = np.concatenate([[0], ends[:-1]])
    out: dict[str, Source] = {}
    for i, (s, e) in enumerate(zip(starts, ends)):
        if str(d["split"][i]) != split:
            continue
        name = str(d["source"][i])
        quat = d["eef_quat"][s:e]
        src = out.setdefault(name, Source(name, float(d["fps"][i]), [], [], None if np.isnan(quat).any() else [],
                                          []))
        src.actions.append(d["actions"][s:e].astype(np.float64))
        src.eef_pos.append(d["eef_pos"][s:e].astype(np.float64))
        if src.eef_euler is not None:
            src.eef_euler.append(euler_xyz(quat))
        src.truth.append(d["truth"][s:e])
    return out


def pad(episodes: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    lengths = np.array([len(e) for e in episodes])
    out = np.zeros((len(episodes), lengths.max()) + episodes[0].shape[1:], episodes[0].dtype)
    for i, e in enumerate(episodes):
        out[i, :len(e)] = e
    return out, lengths


def scores(pred: list[np.ndarray], true: list[np.ndarray], fps: float) -> dict[str, float]:
    """Sums (not yet divided) of every score over episodes, so sources and splits can be pooled."""
    k = int(round(0.1 * fps))
    acc = dict(steps=0, exact=0, move=0, tilt=0, rotate=0, gripper=0, tol=0, nonstop=0, nonstop_steps=0,
               pred_segments=0, true_segments=0)
    for p, t in zip(pred, true):
        n = len(t)
        eq = np.all(p == t, axis=1)
        acc["steps"] += n
        acc["exact"] += int(eq.sum())
        acc["move"] += int(np.all(p[:, :3] == t[:, :3], axis=1).sum())
        acc["tilt"] += int((p[:, 3] == t[:, 3]).sum())
        acc["rotate"] += int((p[:, 4] == t[:, 4]).sum())
        acc["gripper"] += int((p[:, 5] == t[:, 5]).sum())
        ok = eq.copy()
        for s in range(-k, k + 1):
            if s:
                lo, hi = max(0, -s), min(n, n - s)
                ok[lo:hi] |= np.all(p[lo:hi] == t[lo + s:hi + s], axis=1)
        acc["tol"] += int(ok.sum())
        moving = np.any(t != 0, axis=1)
        acc["nonstop"] += int(eq[moving].sum())
        acc["nonstop_steps"] += int(moving.sum())
        acc["pred_segments"] += len(segment_bounds(p)[0])
        acc["true_segments"] += len(segment_bounds(t)[0])
    return acc


def rates(acc: dict) -> dict[str, float]:
    n = max(acc["steps"], 1)
    return {"exact": acc["exact"] / n, "move": acc["move"] / n, "tilt": acc["tilt"] / n,
            "rotate": acc["rotate"] / n, "gripper": acc["gripper"] / n, "tol": acc["tol"] / n,
            "nonstop": acc["nonstop"] / max(acc["nonstop_steps"], 1),
            "overseg": acc["pred_segments"] / max(acc["true_segments"], 1)}


def pool(accs) -> dict:
    out: dict = {}
    for a in accs:
        for k, v in a.items():
            out[k] = out.get(k, 0) + v
    return out


def default_for(signal: str, src: Source) -> AdaptiveConfig:
    """The labeler's defaults for a signal of this source (`motion.default_config`)."""
    if signal == "actions":
        return default_config("actions")
    return default_config("states", euler=signal == "states" and src.eef_euler is not None)


def label_adaptive(src: Source, signal: str, config: AdaptiveConfig) -> list[np.ndarray]:
    sig = src.signal(signal)
    q01, q99 = action_stats(np.concatenate(sig))
    batch, lengths = pad(sig)
    codes = label_batch(batch, lengths, src.fps, q01, q99, config=config)
    return [codes[i, :n] for i, n in enumerate(lengths)]


def label_fixed(src: Source, signal: str, theta: float) -> list[np.ndarray]:
    batch, lengths = pad(src.signal(signal))
    codes = label_batch(batch, lengths, src.fps, method="fixed",
                        config=FixedConfig(threshold=float(theta), gripper_threshold=BASELINE_GRIPPER))
    return [codes[i, :n] for i, n in enumerate(lengths)]


def threshold_unit(src: Source, signal: str) -> float:
    """The fixed baseline's θ unit, as `MotionLabeler.fixed_relative_threshold` defines it: the largest of the
    x, y, z half-ranges (q99 - q01) / 2 of the labeler's input."""
    q01, q99 = action_stats(np.concatenate(src.signal(signal)))
    return float(np.max(q99[:3] - q01[:3]) / 2) or 1.0


def tuned_fixed(src: Source, signal: str) -> tuple[float, dict]:
    """(relative θ, score sums) of the fixed baseline at its best θ on this very source (in its favour)."""
    unit = threshold_unit(src, signal)
    best = None
    for rel in FIXED_GRID:
        acc = scores(label_fixed(src, signal, rel * unit), src.truth, src.fps)
        if best is None or acc["exact"] > best[1]["exact"]:
            best = (float(rel), acc)
    return best


def command_mismatch(src: Source, before: int = 1, after: int = 4) -> tuple[int, int]:
    """(steps, steps where the truth's move words disagree with the commands): a rough count of what no labeler
    reading the actions can get right. The commands of t - before .. t + after (the controller's lag) are averaged;
    a step disagrees where an axis the truth names has no command (under 15% of the largest commanded axis, or
    nothing commanded at all) or the opposite one, or an axis the truth does not name carries most of a clear
    command (over 60% of the largest, which is over 0.15 of the command range)."""
    steps = bad = 0
    for actions, truth in zip(src.actions, src.truth):
        n = len(truth)
        csum = np.concatenate([np.zeros((1, 3)), np.cumsum(actions[:, :3], axis=0)])
        lo, hi = np.clip(np.arange(n) - before, 0, n), np.clip(np.arange(n) + after + 1, 0, n)
        mean = (csum[hi] - csum[lo]) / (hi - lo)[:, None]
        big = np.abs(mean).max(axis=1) + 1e-12
        named = truth[:, :3] != 0
        silent = (np.sign(mean) != truth[:, :3]) | (np.abs(mean) < 0.15 * big[:, None]) | (big[:, None] < 0.03)
        extra = (np.abs(mean) > 0.6 * big[:, None]) & (big[:, None] > 0.15)
        bad += int(np.any(named & silent | ~named & extra, axis=1).sum())
        steps += n
    return steps, bad

