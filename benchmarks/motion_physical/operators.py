"""Operator models that drive a simulated arm the way people and scripts drive real ones.

Each operator is a small state machine: at the start of a segment it draws what to do next (a move, a rotation, a
pause, a slow drift, a grasp, a push against the table or an end stop) from its own random generator, looking at
where the hand is (so it stays in the workspace, as a person would), and then emits one command per step. The
command is a robosuite OSC_POSE action: xyz and axis-angle deltas in [-1, 1] (world frame) and the gripper
(-1 open, +1 close). What the hand really does is decided by the physics and the controller, not by the operator:
the command lags, saturates against contact and end stops, and carries the operator's noise.

Sources (all at 20 Hz):
* phone: continuous 6-DoF hand motion with tremor on every channel (rotation noise included), smooth ramps;
* spacemouse: continuous with a deadband, cross-talk of translation into rotation, slow drifts;
* keyboard: command pulse trains (+-1 for 1-2 steps with gaps of 1-4 steps), single-key rotation taps;
* contact: phone-like, plus pushing down on the table and into the controller's position limits (end stops).
"""

from __future__ import annotations

import numpy as np

DEG = np.pi / 180.0


def _profile(n: int, ramp: int) -> np.ndarray:
    """A trapezoid 0 -> 1 -> 0 over n steps with ramps of `ramp` steps (a hand accelerates and brakes)."""
    t = np.arange(n, dtype=np.float64)
    ramp = max(1, min(ramp, n // 2))
    return np.clip(np.minimum((t + 1) / ramp, (n - t) / ramp), 0.0, 1.0)


class Operator:
    """Base: a queue of per-step commands, refilled one segment at a time."""

    fps = 20.0

    def __init__(self, rng: np.random.Generator, home: np.ndarray):
        self.rng = rng
        self.home = np.asarray(home, dtype=np.float64)
        self.queue: list[np.ndarray] = []
        self.grip = -1.0  # open
        self.angles = np.zeros(3)  # rough running sum of rotation commands, to keep the wrist in range
        self.noise = np.zeros(6)

    def steps(self, seconds: float) -> int:
        return max(1, int(round(seconds * self.fps)))

    def act(self, pos: np.ndarray) -> np.ndarray:
        while not self.queue:
            self.plan(pos)
        cmd = self.queue.pop(0)
        self.angles += cmd[3:6] * 0.12  # rough realized share of a rotation command (tracking lag)
        out = np.concatenate([cmd[:6] + self.tremor(), [self.grip]])
        return np.clip(out, -1.0, 1.0)

    def tremor(self) -> np.ndarray:
        return np.zeros(6)

    # --- segment helpers -----------------------------------------------------------------------------------
    def direction(self, pos: np.ndarray, axes: int, reach: float = 0.12) -> np.ndarray:
        """A direction over `axes` random position axes, pointing back towards home where the hand is far out."""
        rng = self.rng
        d = np.zeros(3)
        chosen = rng.choice(3, size=axes, replace=False)
        for k, i in enumerate(chosen):
            sign = rng.choice([-1.0, 1.0])
            off = pos[i] - self.home[i]
            if abs(off) > reach:
                sign = -np.sign(off)
            d[i] = sign * (1.0 if k == 0 else rng.uniform(0.55, 1.0))
        return d

    def rot_sign(self, i: int) -> float:
        if abs(self.angles[i]) > 35 * DEG:
            return -float(np.sign(self.angles[i]))
        return float(self.rng.choice([-1.0, 1.0]))

    def push(self, rows: np.ndarray) -> None:
        self.queue.extend(np.asarray(rows, dtype=np.float64))

    def pause(self, seconds: float) -> None:
        self.push(np.zeros((self.steps(seconds), 6)))

    def smooth_move(self, vec6: np.ndarray, seconds: float, ramp_s: float) -> None:
        n = self.steps(seconds)
        self.push(_profile(n, self.steps(ramp_s))[:, None] * vec6[None, :])

    def toggle_grip(self) -> None:
        self.pause(self.rng.uniform(0.2, 0.6))
        self.grip = -self.grip
        self.pause(self.rng.uniform(0.3, 0.8))

    def plan(self, pos: np.ndarray) -> None:
        raise NotImplementedError


class PhoneOperator(Operator):
    """Continuous 6-DoF teleop (a phone held in the hand): smooth moves and turns, tremor on every channel."""

    def __init__(self, rng, home):
        super().__init__(rng, home)
        self.sigma_pos = rng.uniform(0.02, 0.05)
        self.sigma_rot = rng.uniform(0.015, 0.04)
        self.rho = rng.uniform(0.4, 0.75)

    def tremor(self) -> np.ndarray:
        sigma = np.array([self.sigma_pos] * 3 + [self.sigma_rot] * 3)
        self.noise = self.rho * self.noise + np.sqrt(1 - self.rho ** 2) * sigma * self.rng.standard_normal(6)
        return self.noise

    def plan(self, pos):
        rng = self.rng
        kind = rng.choice(["move", "move", "move", "moverot", "rotate", "pause", "pause", "drift", "grip"])
        if kind in ("move", "moverot"):
            vec = np.zeros(6)
            vec[:3] = self.direction(pos, int(rng.choice([1, 2, 3], p=[0.5, 0.35, 0.15]))) * rng.uniform(0.25, 0.7)
            if kind == "moverot":
                i = int(rng.integers(3))
                vec[3 + i] = self.rot_sign(i) * rng.uniform(0.25, 0.6)
            self.smooth_move(vec, rng.uniform(0.7, 2.2), rng.uniform(0.1, 0.3))
        elif kind == "rotate":
            i = int(rng.integers(3))
            vec = np.zeros(6)
            vec[3 + i] = self.rot_sign(i) * rng.uniform(0.2, 0.6)
            self.smooth_move(vec, rng.uniform(0.5, 1.4), rng.uniform(0.1, 0.2))
        elif kind == "pause":
            self.pause(rng.uniform(0.4, 1.6))
        elif kind == "drift":
            vec = np.zeros(6)
            vec[:3] = self.direction(pos, 1) * rng.uniform(0.07, 0.14)
            self.smooth_move(vec, rng.uniform(1.2, 2.5), 0.2)
        else:
            self.toggle_grip()


class SpaceMouseOperator(PhoneOperator):
    """A 6-DoF puck: a deadband silences small hand motion, pushing the puck also tilts it a little."""

    def __init__(self, rng, home):
        super().__init__(rng, home)
        self.deadband = rng.uniform(0.03, 0.06)
        self.leak = rng.uniform(0.03, 0.08) * rng.choice([-1.0, 1.0], size=3)
        self.sigma_pos = rng.uniform(0.03, 0.06)
        self.sigma_rot = rng.uniform(0.015, 0.035)

    def act(self, pos):
        out = super().act(pos)
        out[3:6] += self.leak * out[[1, 0, 2]]  # pushing the puck sideways rolls it
        pose = out[:6]
        pose[np.abs(pose) < self.deadband] = 0.0
        out[:6] = pose
        return np.clip(out, -1, 1)


class KeyboardOperator(Operator):
    """Key presses: every held key is a pulse train of +-1 commands (1-2 steps on, 1-4 off); taps rotate."""

    def __init__(self, rng, home):
        super().__init__(rng, home)
        self.gain = rng.uniform(0.35, 0.7)
        self.rot_gain = rng.uniform(0.3, 0.6)

    def pulses(self, vec6: np.ndarray, seconds: float, gap_max: int) -> None:
        n = self.steps(seconds)
        rows, t = [], 0
        while t < n:
            on, off = int(self.rng.integers(1, 3)), int(self.rng.integers(1, gap_max + 1))
            rows += [vec6] * on + [np.zeros(6)] * off
            t += on + off
        self.push(np.array(rows[:n] + [np.zeros(6)]))

    def plan(self, pos):
        rng = self.rng
        kind = rng.choice(["keys", "keys", "keys", "rotkey", "tap", "pause", "pause", "grip"])
        vec = np.zeros(6)
        if kind == "keys":
            vec[:3] = np.sign(self.direction(pos, int(rng.choice([1, 2], p=[0.75, 0.25])))) * self.gain
            self.pulses(vec, rng.uniform(0.8, 2.4), int(rng.choice([1, 2, 3, 4])))
        elif kind == "rotkey":
            i = int(rng.integers(3))
            vec[3 + i] = self.rot_sign(i) * self.rot_gain
            self.pulses(vec, rng.uniform(0.6, 1.5), 2)
        elif kind == "tap":  # one short rotation-only tap
            i = int(rng.integers(3))
            vec[3 + i] = self.rot_sign(i) * self.rot_gain
            self.push(np.array([vec] * int(rng.integers(2, 4))))
            self.pause(rng.uniform(0.5, 1.0))
        elif kind == "pause":
            self.pause(rng.uniform(0.4, 1.5))
        else:
            self.toggle_grip()


class ContactOperator(PhoneOperator):
    """Phone-like teleop that also presses down on the table and drives into the controller's end stops."""

    def __init__(self, rng, home):
        super().__init__(rng, home)
        self.sigma_rot = rng.uniform(0.01, 0.03)

    def plan(self, pos):
        rng = self.rng
        kind = rng.choice(["press", "endstop", "move", "pause", "grip", "other"])
        vec = np.zeros(6)
        if kind == "press":  # down until the fingers meet the table, keep pressing, then lift a bit
            vec[2] = -rng.uniform(0.4, 0.8)
            vec[:2] = self.direction(pos, 1)[:2] * rng.uniform(0.0, 0.3)
            self.smooth_move(vec, rng.uniform(2.2, 3.5), 0.15)
            self.pause(rng.uniform(0.3, 0.8))
            up = np.zeros(6)
            up[2] = rng.uniform(0.4, 0.7)
            self.smooth_move(up, rng.uniform(0.8, 1.5), 0.15)
        elif kind == "endstop":  # a long push along x or y into the position limit
            i = int(rng.integers(2))
            vec[i] = rng.choice([-1.0, 1.0]) * rng.uniform(0.4, 0.8)
            self.smooth_move(vec, rng.uniform(1.8, 3.0), 0.15)
        elif kind == "move":
            vec[:3] = self.direction(pos, int(rng.choice([1, 2]))) * rng.uniform(0.3, 0.7)
            self.smooth_move(vec, rng.uniform(0.7, 1.8), 0.2)
        elif kind == "pause":
            self.pause(rng.uniform(0.4, 1.2))
        elif kind == "grip":
            self.toggle_grip()
        else:
            super().plan(pos)


OPERATORS = {"phone": PhoneOperator, "spacemouse": SpaceMouseOperator, "keyboard": KeyboardOperator,
             "contact": ContactOperator}
