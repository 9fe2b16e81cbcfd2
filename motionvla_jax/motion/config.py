"""Every constant of the two labelers, in frozen dataclasses validated on construction.

Durations are in seconds and become steps through the dataset's control frequency (`window_steps`), so a 5 Hz
and a 20 Hz dataset behave the same in time. The adaptive labeler works on normalized actions (see
`normalize.py`); its thresholds are in *normalized seconds*: moving at the dataset's q99 step for one second
covers 1.0. The defaults were chosen on the physical benchmark's tune split (benchmarks/motion_physical/tune.py) and are
reported on its held-back split by `benchmarks/motion_quality.py` (numbers and reasons in docs/motion.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Literal

Direction = Literal["forward", "backward"]
NormalizationMode = Literal["group", "scale", "affine"]


def _check(cond: bool, cls: str, msg: str) -> None:
    if not cond:
        raise ValueError(f"{cls}: {msg}")


def window_steps(seconds: float, fps: float) -> int:
    """A duration as a whole number of steps at `fps`, at least one step."""
    return max(1, half_width_steps(seconds, fps))


def half_width_steps(seconds: float, fps: float) -> int:
    """A duration as a whole number of steps at `fps`, rounded half up; may be 0."""
    return int(math.floor(seconds * fps + 0.5))


@dataclass(frozen=True)
class AdaptiveConfig:
    """The paper's labeler: adaptive thresholds (eq. 1) and fast/mid/slow windows (eqs. 2-5).

    fast_s, mid_s, slow_s: window lengths Δt_f, Δt_m, Δt_s (s). tau_s: the threshold window τ of eq. 1 (s).
    gripper_s: how far ahead (or back) a gripper command change is seen (s).
    gripper_behind_s: forward windows only: the word also stays this long after the change (s; 0 = never). The
      guide puts the word on about 0.1 s before and 0.15 s after the step where the command takes its new value.
    move_threshold: the predefined T of eqs. 2-5 on the position's displacement norm (normalized seconds).
    angle_threshold: the same T for each of roll, pitch and yaw, which are detected as 1-D paths.
    axis_thresholds: T_base_i of eq. 1 for x, y, z, roll, pitch, yaw (normalized seconds).
    beta: β of eq. 1 (s): one unit of recent mean normalized speed |u_i| raises T_i by β.
    axis_share: a moving axis gets its word when it carries at least this share of the displacement norm.
    gripper_threshold: |change of the gripper command| (raw units, 1 = open) that makes a gripper word.
    smooth_s: half-width (s) of the majority vote that smooths each pose word (x, y, z, tilt, rotate) over the
      steps t - h .. t + h, h = round(smooth_s * fps); 0 (or h = 0) turns it off.
    extend: a mid or slow window that fires labels every step it spans, not only its first (forward) step.
    direction: "forward" windows start at step t (the label describes the upcoming motion); "backward" windows
      end at step t (the paper's literal notation).
    normalization: "group" (default) one slope 2 / span for x, y, z and one for roll, pitch, yaw, the span being the
      widest q99 - q01 of the group (keeps the path's geometry); "scale" keeps zero at zero per dimension
      (x * 2 / (q99 - q01)); "affine" is the literal OpenVLA map 2 (x - q01) / (q99 - q01) - 1. clip: normalized
      values are clipped to [-clip, clip].
    gap_s: command gaps up to this long (s) do not break the every-step tests of the mid and slow windows: a
      step counts as moving when its group moved at it or at any of the round(gap_s * fps) steps before it (an
      extension: key pulse trains drive an arm that never comes to rest between pulses; 0 = the paper's test).
    delay_s: the pose words of step t are those computed at step t - round(delay_s * fps) (the first steps are
      stop): a command moves the hand only after the controller's lag (an extension for action input; 0 = off).
    continue_last: the last step of an episode copies the code of the step before it (the annotation guide: the
      last step continues the final motion; ECoT does the same). A state path has no motion after its last state.
    move_floor, angle_floor: physical speed floors for **state input only** (m/s of the hand, rad/s of each
      base-frame rotation axis; None = off): a window fires only if it also covers floor * its length in the
      input's own units. They break scale invariance on purpose (metres and radians are physical); never set
      them for action input, whose units are a dataset's convention (`STATE_CONFIG` sets them).
    drift_s: the drift window (s; 0 = off), an extension for the guide's "slow but steady drift is motion": a
      window of this length that lies wholly inside the episode marks the step at its centre as moving when
      (1) its displacement exceeds drift_share times the slow window's gate scaled to its length (a share of
      the slow gate's speed), (2) it is straight: its L1 displacement is at least drift_straight times the L1
      path length of its mid windows, and (3) it is steady: no mid window inside it moves less than
      drift_steady times the window's mean over a mid window. Its words come from its own displacement, and
      only where no fast, mid or slow window gives the step a displacement. drift_s >= mid_s.
    min_segment_s: a segment is one intention (an extension): after the majority vote, a run of identical pose words
      (x, y, z, tilt, rotate) shorter than round(min_segment_s * fps) steps does not start a segment of its own. It
      takes the words of the nearest long enough run before it when that run moves (a brief pause, a short reversal
      or a wobble inside a stroke continues the stroke), else of the nearest long run after it when that one moves
      (the first steps of a motion), else it stays as it is (a short motion between two rests). A rest at either
      end of the episode counts as long (it continues the rest before or after the episode). 0 = off.
    stroke_words: the move words of a stroke come from its net motion (an extension; the guide names an axis from
      its motion "within the segment"): after `min_segment_s`, a stroke is a maximal run of steps with a move word
      in which each step's move words share a direction with the step before it (an axis with the same sign) and
      none opposes it (no axis with the opposite sign); its steps all get the words of the sum of the normalized
      input u over it: axis i where u_i^2 >= axis_share^2 |u_xyz|^2, with its sign. Curving strokes keep one name.
    rotation_config: where set, the tilt and rotate words come from labelling the same input with this config
      (every other word from this one): a realized path without orientation carries the commands' rotation, which
      the action defaults label (`default_config("states", euler=False)`). None = this config labels everything.
    """

    fast_s: float = 0.1
    mid_s: float = 0.22
    slow_s: float = 0.3
    tau_s: float = 0.3
    gripper_s: float = 0.1
    gripper_behind_s: float = 0.2
    move_threshold: float = 0.12
    angle_threshold: float = 0.085
    axis_thresholds: tuple[float, float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    beta: float = 0.0
    axis_share: float = 0.32
    gripper_threshold: float = 0.5
    smooth_s: float = 0.16
    extend: bool = True
    direction: Direction = "forward"
    normalization: NormalizationMode = "group"
    clip: float = 1.0
    gap_s: float = 0.26
    delay_s: float = 0.035
    continue_last: bool = True
    move_floor: float | None = None
    angle_floor: float | None = None
    drift_s: float = 0.0
    drift_share: float = 0.4
    drift_straight: float = 0.75
    drift_steady: float = 0.45
    min_segment_s: float = 0.1
    stroke_words: bool = False
    rotation_config: AdaptiveConfig | None = None

    def __post_init__(self) -> None:
        name = type(self).__name__
        for field in ("fast_s", "mid_s", "slow_s", "tau_s", "gripper_s"):
            value = getattr(self, field)
            _check(math.isfinite(value) and value > 0, name,
                   f"{field} must be a positive number of seconds, got {value!r}")
        _check(math.isfinite(self.gripper_behind_s) and self.gripper_behind_s >= 0, name,
               f"gripper_behind_s must be >= 0 seconds, got {self.gripper_behind_s!r}")
        for field in ("gap_s", "delay_s"):
            value = getattr(self, field)
            _check(math.isfinite(value) and value >= 0, name, f"{field} must be >= 0 seconds, got {value!r}")
        _check(self.fast_s <= self.mid_s <= self.slow_s, name,
               f"windows must satisfy fast_s <= mid_s <= slow_s, got {self.fast_s}, {self.mid_s}, {self.slow_s}")
        _check(math.isfinite(self.move_threshold) and self.move_threshold > 0, name,
               f"move_threshold must be > 0, got {self.move_threshold!r}")
        _check(math.isfinite(self.angle_threshold) and self.angle_threshold > 0, name,
               f"angle_threshold must be > 0, got {self.angle_threshold!r}")
        _check(len(self.axis_thresholds) == 6 and all(math.isfinite(v) and v >= 0 for v in self.axis_thresholds),
               name, f"axis_thresholds must be six numbers >= 0 (x, y, z, roll, pitch, yaw), got "
               f"{self.axis_thresholds!r}")
        _check(math.isfinite(self.beta) and self.beta >= 0, name, f"beta must be >= 0, got {self.beta!r}")
        _check(0 < self.axis_share <= 1, name, f"axis_share must be in (0, 1], got {self.axis_share!r}")
        _check(math.isfinite(self.gripper_threshold) and self.gripper_threshold > 0, name,
               f"gripper_threshold must be > 0, got {self.gripper_threshold!r}")
        _check(math.isfinite(self.smooth_s) and self.smooth_s >= 0, name,
               f"smooth_s must be >= 0 seconds, got {self.smooth_s!r}")
        _check(self.direction in ("forward", "backward"), name,
               f"direction must be 'forward' or 'backward', got {self.direction!r}")
        _check(self.normalization in ("group", "scale", "affine"), name,
               f"normalization must be 'group', 'scale' or 'affine', got {self.normalization!r}")
        for field in ("move_floor", "angle_floor"):
            value = getattr(self, field)
            _check(value is None or (math.isfinite(value) and value >= 0), name,
                   f"{field} must be None or >= 0 (m/s or rad/s of a state path), got {value!r}")
        _check(math.isfinite(self.clip) and self.clip > 0, name, f"clip must be > 0, got {self.clip!r}")
        _check(math.isfinite(self.drift_s) and (self.drift_s == 0 or self.drift_s >= self.mid_s), name,
               f"drift_s must be 0 (off) or >= mid_s ({self.mid_s}), got {self.drift_s!r}")
        _check(math.isfinite(self.drift_share) and self.drift_share > 0, name,
               f"drift_share must be > 0, got {self.drift_share!r}")
        for field in ("drift_straight", "drift_steady"):
            value = getattr(self, field)
            _check(math.isfinite(value) and 0 <= value <= 1, name, f"{field} must be in [0, 1], got {value!r}")
        _check(math.isfinite(self.min_segment_s) and self.min_segment_s >= 0, name,
               f"min_segment_s must be >= 0 seconds, got {self.min_segment_s!r}")
        rot = self.rotation_config
        if isinstance(rot, dict):  # as JSON gives it (a saved config): lists become tuples
            unknown = sorted(set(rot) - {f.name for f in fields(AdaptiveConfig)})
            _check(not unknown, name, f"rotation_config: unknown field(s) {unknown}")
            rot = AdaptiveConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in rot.items()})
            object.__setattr__(self, "rotation_config", rot)
        _check(rot is None or (isinstance(rot, AdaptiveConfig) and rot.rotation_config is None), name,
               f"rotation_config must be None or an AdaptiveConfig without a rotation_config of its own, got {rot!r}")


# The labeler's defaults for a realized end-effector path (state input: metres, and radians from eef_euler), chosen
# on the physical benchmark's tune split like AdaptiveConfig()'s (benchmarks/motion_physical/tune.py --signals
# states --floors; docs/motion.md). A path is smooth where commands pulse (no gap tolerance) and its units are
# physical, so the gates have speed floors: a window moves only at >= 6 cm/s of the hand (the guide's jitter
# limit is about 1 cm per 0.2 s) and a rotation axis only at >= 0.2 rad/s (11.5 deg/s; the guide's rotation
# needs about 5 deg/s held for 8-10 deg), whatever the dataset's range.
STATE_CONFIG = AdaptiveConfig(slow_s=0.45, move_threshold=0.1, angle_threshold=0.04, smooth_s=0.25, gap_s=0.0,
                              move_floor=0.06, angle_floor=0.2, drift_s=1.0, min_segment_s=0.15)


def default_config(signal: str = "actions", *, euler: bool = True) -> AdaptiveConfig:
    """The adaptive labeler's defaults for its input: "actions" (scale-free, AdaptiveConfig()) or "states" (a path
    in metres: `STATE_CONFIG`). Without eef_euler (euler=False) the rotation columns of a state signal are the
    actions' own, in the dataset's units: the tilt and rotate words then come from the action defaults
    (`rotation_config`), so they are the words the action preset gives those commands, and the position is the
    state preset's."""
    if signal == "actions":
        return AdaptiveConfig()
    if signal != "states":
        raise ValueError(f"signal must be 'actions' or 'states', got {signal!r}")
    if euler:
        return STATE_CONFIG
    return replace(STATE_CONFIG, angle_threshold=AdaptiveConfig().angle_threshold, angle_floor=None,
                   rotation_config=AdaptiveConfig())


@dataclass(frozen=True)
class FixedConfig:
    """The ECoT-style baseline on raw (unnormalized) values; REFERENCE_ALGORITHMS.md §1.3-1.4.

    threshold: θ in the input's units. lookahead: window of lookahead + 1 states (ECoT: 4 states).
    l1_cap: the translation L1 norm is capped at l1_cap * θ. angle_divisor: angle deltas are divided by this.
    gripper_threshold: threshold of the gripper change; None = θ, as ECoT does.
    repeat_last: the last step repeats the label of the step before it, as ECoT does.
    """

    threshold: float = 0.03
    lookahead: int = 3
    l1_cap: float = 3.0
    angle_divisor: float = 10.0
    gripper_threshold: float | None = None
    repeat_last: bool = True

    def __post_init__(self) -> None:
        name = type(self).__name__
        _check(math.isfinite(self.threshold) and self.threshold > 0, name,
               f"threshold must be > 0, got {self.threshold!r}")
        _check(isinstance(self.lookahead, int) and self.lookahead >= 1, name,
               f"lookahead must be an int >= 1, got {self.lookahead!r}")
        _check(math.isfinite(self.l1_cap) and self.l1_cap > 0, name, f"l1_cap must be > 0, got {self.l1_cap!r}")
        _check(math.isfinite(self.angle_divisor) and self.angle_divisor > 0, name,
               f"angle_divisor must be > 0, got {self.angle_divisor!r}")
        _check(self.gripper_threshold is None or (math.isfinite(self.gripper_threshold) and self.gripper_threshold > 0),
               name, f"gripper_threshold must be None or > 0, got {self.gripper_threshold!r}")

    @property
    def effective_gripper_threshold(self) -> float:
        return self.threshold if self.gripper_threshold is None else self.gripper_threshold
