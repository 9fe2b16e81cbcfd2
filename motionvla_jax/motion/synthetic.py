"""Synthetic episodes with known ground-truth motion codes, for the quality benchmark and the tests.

An episode is a chain of segments of constant velocity: straight moves along one axis, diagonals over two or
three axes, rotations (roll, pitch or yaw), gripper events (the arm still, the gripper command switching at the
segment's end) and pauses. Every step's true code is its segment's code. Conditions vary what breaks a fixed
threshold: the action scale, the control rate, the mix of fast and slow moves, and noise on every commanded
delta of two kinds: jitter that grows with the speed of the current segment (the paper's "jitter caused by
high-speed motion") and a constant sensor-noise floor that is there in pauses too. Nothing here knows the
labelers' windows or thresholds.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from motionvla_jax.motion.config import AdaptiveConfig
from motionvla_jax.motion.errors import MotionInputError

Speeds = Literal["fast", "slow", "mixed"]
KINDS = ("straight", "diagonal", "rotation", "gripper", "pause")
# Rotation rates are ANGLE_RATIO times translation rates (radians vs metres, the ratio ECoT's divisor assumes).
ANGLE_RATIO = 10.0
# The labeler's settings chosen on this generator (seed 0) before the physical benchmark existed. Its truth is each
# step's own command, with no controller lag and a gripper word on the 0.45 s before a switch, so the defaults
# chosen on real physics (AdaptiveConfig()) do not fit it; the synthetic benchmark reports both.
SYNTHETIC_TUNED = AdaptiveConfig(
    fast_s=0.25, mid_s=0.27, slow_s=0.9, tau_s=0.7, gripper_s=0.45, gripper_behind_s=0.0, move_threshold=0.15,
    angle_threshold=0.16, axis_thresholds=(0.04, 0.04, 0.04, 0.01, 0.01, 0.01), beta=0.03, axis_share=0.33,
    smooth_s=0.35, normalization="scale", gap_s=0.0, delay_s=0.0)
SLOW_FACTOR = 0.25


@dataclass(frozen=True)
class Condition:
    """One synthetic dataset. speed: the fast translation speed in units per second before `scale`.

    jitter: noise std per step and dimension, as a fraction of the current segment's per-step displacement, on
      the group that moves (x, y, z during translations, the angles during rotations).
    noise: constant noise std per step and dimension, as a fraction of the fast per-step displacement.
    move_s / pause_s / gripper_s: (min, max) segment durations in seconds.
    """

    name: str
    fps: float = 10.0
    scale: float = 1.0
    jitter: float = 0.0
    noise: float = 0.0
    speeds: Speeds = "mixed"
    num_episodes: int = 16
    segments: tuple[int, int] = (6, 10)
    move_s: tuple[float, float] = (0.8, 2.0)
    pause_s: tuple[float, float] = (0.5, 1.2)
    gripper_s: tuple[float, float] = (0.3, 0.6)
    speed: float = 0.1

    def __post_init__(self) -> None:
        checks = [
            (self.fps > 0, f"fps must be > 0, got {self.fps}"),
            (self.scale > 0, f"scale must be > 0, got {self.scale}"),
            (self.jitter >= 0, f"jitter must be >= 0, got {self.jitter}"),
            (self.noise >= 0, f"noise must be >= 0, got {self.noise}"),
            (self.speeds in ("fast", "slow", "mixed"), f"speeds must be fast, slow or mixed, got {self.speeds!r}"),
            (self.num_episodes >= 1, f"num_episodes must be >= 1, got {self.num_episodes}"),
            (1 <= self.segments[0] <= self.segments[1], f"segments must be 1 <= lo <= hi, got {self.segments}"),
            (self.speed > 0, f"speed must be > 0, got {self.speed}"),
        ]
        for span_name in ("move_s", "pause_s", "gripper_s"):
            lo, hi = getattr(self, span_name)
            checks.append((0 < lo <= hi, f"{span_name} must be 0 < lo <= hi, got {(lo, hi)}"))
        for ok, msg in checks:
            if not ok:
                raise ValueError(f"Condition {self.name!r}: {msg}")


@dataclass(frozen=True)
class SyntheticEpisode:
    actions: np.ndarray  # float32 [T, 7]
    codes: np.ndarray  # int8 [T, 6] ground truth
    fps: float


def _segment(kind: str, rng: np.random.Generator, cond: Condition, gripper_open: bool):
    """(velocity [6] before scale and noise, true code [6], duration s, gripper after, speed per dim [6])."""
    code = np.zeros(6, dtype=np.int8)
    vel = np.zeros(6)
    fast = cond.speeds == "fast" or (cond.speeds == "mixed" and rng.random() < 0.5)
    speed = cond.speed * (1.0 if fast else SLOW_FACTOR)
    if kind in ("straight", "diagonal"):
        count = 1 if kind == "straight" else int(rng.integers(2, 4))
        axes = rng.choice(3, size=count, replace=False)
        signs = rng.choice((-1, 1), size=count)
        # Diagonal components stay within 0.6..1 of each other: a true diagonal, not a straight move with drift.
        mags = rng.uniform(0.6, 1.0, size=count)
        direction = np.zeros(3)
        direction[axes] = signs * mags
        vel[:3] = speed * direction / np.linalg.norm(direction)
        code[axes] = signs
        duration = rng.uniform(*cond.move_s)
    elif kind == "rotation":
        dim = int(rng.integers(3, 6))
        sign = int(rng.choice((-1, 1)))
        vel[dim] = sign * speed * ANGLE_RATIO
        code[3 if dim in (3, 4) else 4] = sign
        duration = rng.uniform(*cond.move_s)
    elif kind == "gripper":
        gripper_open = not gripper_open
        code[5] = 1 if gripper_open else -1
        duration = rng.uniform(*cond.gripper_s)
    else:
        duration = rng.uniform(*cond.pause_s)
    # Jitter grows with the speed of the moving group: translations shake x, y, z; rotations the angles.
    group_speed = np.zeros(6)
    if kind in ("straight", "diagonal"):
        group_speed[:3] = speed
    elif kind == "rotation":
        group_speed[3:] = speed * ANGLE_RATIO
    return vel, code, duration, gripper_open, group_speed


def make_episode(cond: Condition, rng: np.random.Generator) -> SyntheticEpisode:
    """One episode of `cond`; pauses and gripper events never follow themselves (they would merge)."""
    vels, codes, grips, noise_std = [], [], [], []
    gripper_open = bool(rng.random() < 0.5)
    previous = None
    for _ in range(int(rng.integers(cond.segments[0], cond.segments[1] + 1))):
        kind = str(rng.choice(KINDS))
        while kind == previous and kind in ("pause", "gripper"):
            kind = str(rng.choice(KINDS))
        previous = kind
        before = gripper_open
        vel, code, duration, gripper_open, speed = _segment(kind, rng, cond, gripper_open)
        steps = max(1, int(round(duration * cond.fps)))
        vels.append(np.repeat(vel[None] / cond.fps, steps, axis=0))
        codes.append(np.repeat(code[None], steps, axis=0))
        # The command switches on the first step after a gripper segment: its steps are the ones before it.
        grips.append(np.full(steps, float(before)))
        floor = cond.noise * cond.speed * np.r_[np.ones(3), np.full(3, ANGLE_RATIO)]
        noise_std.append(np.tile((cond.jitter * speed + floor) / cond.fps, (steps, 1)))
    if previous == "gripper":  # a switch after the last step would never be seen: end on a short pause
        steps = max(1, int(round(cond.pause_s[0] * cond.fps)))
        vels.append(np.zeros((steps, 6)))
        codes.append(np.zeros((steps, 6), dtype=np.int8))
        grips.append(np.full(steps, float(gripper_open)))
        noise_std.append(np.tile(cond.noise * cond.speed * np.r_[np.ones(3), np.full(3, ANGLE_RATIO)] / cond.fps,
                                 (steps, 1)))
    pose = np.concatenate(vels)
    std = np.concatenate(noise_std)
    pose = pose + rng.normal(0.0, 1.0, size=pose.shape) * std
    actions = np.concatenate([pose * cond.scale, np.concatenate(grips)[:, None]], axis=1)
    return SyntheticEpisode(actions.astype(np.float32), np.concatenate(codes), cond.fps)


def make_dataset(cond: Condition, seed: int = 0) -> list[SyntheticEpisode]:
    """`cond.num_episodes` episodes, reproducible from `seed`."""
    rng = np.random.default_rng(seed)
    return [make_episode(cond, rng) for _ in range(cond.num_episodes)]


def pad_episodes(episodes: list[SyntheticEpisode]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Padded actions [B, T, 7], true codes [B, T, 6] and lengths [B] of a list of episodes."""
    if not episodes:
        raise MotionInputError("pad_episodes: no episodes")
    lengths = np.array([len(e.actions) for e in episodes])
    actions = np.zeros((len(episodes), lengths.max(), 7), dtype=np.float32)
    codes = np.zeros((len(episodes), lengths.max(), 6), dtype=np.int8)
    for i, e in enumerate(episodes):
        actions[i, :lengths[i]] = e.actions
        codes[i, :lengths[i]] = e.codes
    return actions, codes, lengths
