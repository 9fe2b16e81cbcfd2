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
* contact: phone-like, plus pushing down on the table and into the controller's position limits (end stops);
* human: what the four models above leave out of real human teleoperation (a VR controller or phone driving an
  operational-space controller): strokes towards a target with a bell-shaped speed and a curved path, hesitations
  inside a stroke, overshoot and return, small corrections after a stroke, pauses of varied length (0.1-4 s),
  slow drift while holding, and small wrist rotations that come with every stroke;
* bimanual: two arms driven by two such hands whose attention alternates (one arm works while the other holds,
  drifts and trembles), each arm one episode of the dataset.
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


def _bell(n: int) -> np.ndarray:
    """Minimum-jerk speed profile over n steps, normalized to a mean of 1 (a reach's bell-shaped speed)."""
    s = (np.arange(n) + 0.5) / n
    v = 30.0 * s ** 2 * (1 - s) ** 2
    return v / v.mean()


class HumanOperator(Operator):
    """Human teleoperation as it is recorded: goal-directed strokes, hesitations, overshoot, corrections.

    A command of 1 moves the hand at roughly 0.2 m/s under OSC_POSE (the phone model's drifts of 0.07-0.14 make
    1-3 cm/s), so strokes are planned in metres and seconds and turned into commands with that gain.
    """

    GAIN = 0.2  # m/s per unit of command (rough)
    ROT_GAIN = 1.6  # rad/s per unit of rotation command (rough; OSC tracks orientation with a lag)

    def __init__(self, rng, home, busy: float = 1.0):
        super().__init__(rng, home)
        self.sigma_pos = rng.uniform(0.015, 0.045)
        self.sigma_rot = rng.uniform(0.015, 0.04)
        self.rho = rng.uniform(0.5, 0.8)
        self.peak = rng.uniform(0.12, 0.3)  # the operator's typical peak speed (m/s)
        self.wrist = rng.uniform(2.0, 8.0) * DEG  # the rotation that rides along with a stroke (at most)
        self.busy = busy  # < 1: attention shared with another arm, more holding
        self.hold = np.zeros(6)  # a slow drift the hand makes while it "holds still"

    def tremor(self) -> np.ndarray:
        sigma = np.array([self.sigma_pos] * 3 + [self.sigma_rot] * 3)
        self.noise = self.rho * self.noise + np.sqrt(1 - self.rho ** 2) * sigma * self.rng.standard_normal(6)
        return self.noise

    def pause(self, seconds: float) -> None:
        """A still hand is not still: it drifts slowly (under 1.5 cm/s) in one direction while it holds."""
        n = self.steps(seconds)
        self.push(np.tile(self.hold, (n, 1)))

    def held_pause(self) -> None:
        """A pause of varied length: log-normal, 0.1-4 s (a glance, a decision, a look at the scene)."""
        rng = self.rng
        self.hold = np.zeros(6)
        if rng.random() < 0.4:
            self.hold[:3] = rng.normal(0, 1, 3) * rng.uniform(0.002, 0.012) / self.GAIN / np.sqrt(3)
        self.pause(float(np.clip(np.exp(rng.normal(np.log(0.6), 0.8)), 0.1, 4.0)))
        self.hold = np.zeros(6)

    def stroke(self, pos: np.ndarray, dist: float | None = None, axes: int | None = None) -> np.ndarray:
        """A reach towards a target, as people make one: one to three overlapping sub-movements (each with a
        bell-shaped speed; the speed dips between them), whose directions wander a little around the target's (the
        secondary axes drift in and out), an optional hesitation, and the wrist's small rotation along. Returns the
        net motion planned (m)."""
        rng = self.rng
        axes = axes or int(rng.choice([1, 2, 3], p=[0.5, 0.38, 0.12]))
        d = self.direction(pos, axes)
        d /= np.linalg.norm(d)
        dist = dist or float(np.exp(rng.uniform(np.log(0.015), np.log(0.2))))  # fine adjustments to long reaches
        peak = self.peak * rng.uniform(0.5, 1.3) * min(1.0, 0.4 + dist / 0.1)  # short moves are slower
        parts = int(rng.choice([1, 2, 3], p=[0.35, 0.4, 0.25]))
        shares = rng.dirichlet(np.full(parts, 2.0))
        shares = np.sort(shares)[::-1]  # the primary sub-movement first, the corrections after it
        pieces, starts, t0 = [], [], 0
        for share in shares:
            sub = d + rng.normal(0, 0.22, 3) * (d == 0)  # the secondary axes wander
            sub /= np.linalg.norm(sub)
            length = share * dist
            n = max(3, self.steps(length / (peak * rng.uniform(0.7, 1.1) / 1.875)))
            pieces.append(_bell(n)[:, None] * sub[None, :] * length * self.fps / n)
            starts.append(t0)
            t0 += max(1, int(n * rng.uniform(0.55, 1.05)))  # overlap, or a short dip to rest
        n = max(s + len(p) for s, p in zip(starts, pieces))
        vel = np.zeros((n, 3))
        for s0, p in zip(starts, pieces):
            vel[s0:s0 + len(p)] += p
        if n >= 8 and rng.random() < 0.3:  # a hesitation: the hand slows almost to rest for 0.1-0.3 s
            c, w = int(rng.integers(n // 4, 3 * n // 4)), self.steps(rng.uniform(0.1, 0.3))
            vel *= (1.0 - 0.9 * np.exp(-0.5 * ((np.arange(n) - c) / (w / 2.0)) ** 2))[:, None]
        rows = np.zeros((n, 6))
        rows[:, :3] = vel / self.GAIN
        axis = int(rng.integers(3))  # the wrist turns a little with the arm: a few degrees per stroke
        turn = rng.choice([-1.0, 1.0]) * rng.uniform(0.3, 1.0) * self.wrist
        rows[:, 3 + axis] = _bell(n) * turn * self.fps / n / self.ROT_GAIN
        self.push(np.clip(rows, -1, 1))
        return vel.sum(0) / self.fps

    def rotation(self, pos: np.ndarray, with_move: bool) -> None:
        """A deliberate turn of 12-40 degrees at a bell-shaped rate, alone or during a stroke."""
        rng = self.rng
        i = int(rng.integers(3))
        angle = rng.uniform(12, 40) * DEG
        n = self.steps(rng.uniform(0.8, 2.0))
        rows = np.zeros((n, 6))
        rows[:, 3 + i] = self.rot_sign(i) * _bell(n) * angle * self.fps / n / self.ROT_GAIN
        if with_move:
            d = self.direction(pos, 1) * rng.uniform(0.04, 0.12)
            rows[:, :3] = _bell(n)[:, None] * d[None, :] * self.fps / n / self.GAIN
        self.push(np.clip(rows, -1, 1))

    def plan(self, pos):
        rng = self.rng
        kinds = ["stroke"] * 5 + ["rotate", "moverot", "pause", "pause", "drift", "grip"]
        kind = rng.choice(kinds + ["pause"] * int(round(4 * (1 - self.busy))))
        if kind == "stroke":
            net = self.stroke(pos)
            if rng.random() < 0.35:  # overshoot and return: a short reversal of 15-35% of the stroke
                if rng.random() < 0.5:
                    self.pause(rng.uniform(0.0, 0.15))
                back = -net * rng.uniform(0.15, 0.35)
                n = self.steps(rng.uniform(0.25, 0.5))
                self.push(np.concatenate([_bell(n)[:, None] * back[None, :] * self.fps / n / self.GAIN,
                                          np.zeros((n, 3))], axis=1))
            elif rng.random() < 0.35:  # corrections: one or two small moves after a brief stop
                for _ in range(int(rng.integers(1, 3))):
                    self.pause(rng.uniform(0.1, 0.5))
                    self.stroke(pos, dist=rng.uniform(0.01, 0.035), axes=1)
        elif kind in ("rotate", "moverot"):
            self.rotation(pos, kind == "moverot")
        elif kind == "pause":
            self.held_pause()
        elif kind == "drift":  # a slow deliberate creep, 1.5-4 cm/s for 1-3 s
            vec = np.zeros(6)
            vec[:3] = self.direction(pos, 1) * rng.uniform(0.015, 0.04) / self.GAIN
            self.smooth_move(vec, rng.uniform(1.0, 3.0), 0.3)
        else:
            self.toggle_grip()


class BimanualOperator:
    """Two arms, two hands, one person's attention: each arm's hand is a `HumanOperator` that holds more often
    (attention goes to the other arm), so one arm mostly works while the other holds, drifts and trembles.
    `act` takes both hands' positions and returns the two arms' commands side by side ([14])."""

    fps = 20.0

    def __init__(self, rng: np.random.Generator, homes: list[np.ndarray]):
        self.arms = [HumanOperator(rng, home, busy=0.45) for home in homes]

    def act(self, positions: list[np.ndarray]) -> np.ndarray:
        return np.concatenate([arm.act(p) for arm, p in zip(self.arms, positions)])


OPERATORS = {"phone": PhoneOperator, "spacemouse": SpaceMouseOperator, "keyboard": KeyboardOperator,
             "contact": ContactOperator, "human": HumanOperator}
