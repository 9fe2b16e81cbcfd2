"""Simulated "robots" that record the same Meta-World experts the way different Open X-Embodiment datasets do.

OXE datasets disagree on control rate, on the units of their actions, on the axes they are written in and on the
gripper's sign; the paper's claim is that action tokens then mean different things across them while motion words
do not. A ``RobotConvention`` is one such recording convention for the stage-1 source data:

* ``control_hz``: 5, 10 or 20 Hz: one step aggregates ``80 / control_hz`` physics commands (their sum is the
  displacement; ``metaworld_env.standard_action``);
* ``unit``: ``"m"`` (metres per step), ``"cm"`` (centimetres per step) or ``"normalized"`` (a velocity command in
  [-1, 1]: the window's mean per-physics-step command, Meta-World's own action scale);
* ``axes``: the stored xyz as components of the standard frame's (+x forward, +y left, +z up) -- declared, so the
  standardization (``data.declared`` ``axes``) and the motion labels see one frame;
* ``gripper``: ``"open1"`` (1 = open, 0 = closed), ``"closed1"`` (1 = closed, 0 = open) or ``"effort"`` (-1 = open,
  +1 = closed, Meta-World's grip effort) -- declared through the gripper rule.

Each robot's data is a real RLDS dataset of its own name with its own statistics and a ``motionvla_dataset.json``
declaration beside it, exactly as a user declares their own robot (docs/own_data.md). Units and rate are *not*
standardized away (no OXE standardization does that); each dataset's q01/q99 normalization is all that sees them.
The declaration's ``notes`` say them, and ``command`` turns a standardized action back into the simulator's command.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from motionvla_jax.sim import metaworld_env as mw

UNITS = ("m", "cm", "normalized")
GRIPPERS = ("open1", "closed1", "effort")
RATES = (5.0, 10.0, 20.0)  # physics rate 80 Hz / (16, 8, 4) sub-steps


@dataclasses.dataclass(frozen=True)
class RobotConvention:
    name: str  # the dataset name (DATA_DIR/NAME/1.0.0, DATA_DIR/NAME/motionvla_dataset.json)
    control_hz: float = mw.CONTROL_HZ
    unit: str = "m"
    axes: tuple[str, str, str] = ("x", "y", "z")  # standard axis i = stored component axes[i] (as declared)
    gripper: str = "open1"

    def __post_init__(self):
        if self.control_hz not in RATES:
            raise mw.SimError(f"robot {self.name}: control_hz must be one of {RATES}, got {self.control_hz}")
        if self.unit not in UNITS:
            raise mw.SimError(f"robot {self.name}: unit must be one of {UNITS}, got {self.unit!r}")
        if self.gripper not in GRIPPERS:
            raise mw.SimError(f"robot {self.name}: gripper must be one of {GRIPPERS}, got {self.gripper!r}")
        if sorted(a[-1] for a in self.axes) != list("xyz") or any(a not in ("x", "y", "z", "-x", "-y", "-z")
                                                                  for a in self.axes):
            raise mw.SimError(f"robot {self.name}: axes must name x, y, z once each (optional '-'), got {self.axes}")

    @property
    def substeps(self) -> int:
        return int(round(mw.SIM_HZ / self.control_hz))

    @property
    def scale(self) -> float:
        """Stored xyz per metre of displacement in one step."""
        return {"m": 1.0, "cm": 100.0, "normalized": 1.0 / (self.substeps * mw.ACTION_SCALE_M)}[self.unit]

    # -- the stored vectors --------------------------------------------------------------------------------
    def _to_stored_axes(self, std: np.ndarray) -> np.ndarray:
        """Standard-frame xyz -> the robot's stored components (the inverse of the declared ``axes``)."""
        std = np.asarray(std, np.float64)
        out = np.zeros_like(std)
        for i, a in enumerate(self.axes):
            out[..., "xyz".index(a[-1])] = (-1.0 if a[0] == "-" else 1.0) * std[..., i]
        return out

    def encode_actions(self, standard: np.ndarray) -> np.ndarray:
        """float32 [T, 7] as this robot stores them, from the project's standard actions [T, 7] (metres, standard
        frame, gripper 1 = open) recorded at this robot's rate."""
        standard = np.asarray(standard, np.float64).reshape(-1, 7)
        out = np.zeros_like(standard)
        out[:, :3] = self._to_stored_axes(standard[:, :3]) * self.scale
        is_open = standard[:, 6] >= 0.5
        out[:, 6] = {"open1": is_open * 1.0, "closed1": (~is_open) * 1.0,
                     "effort": np.where(is_open, -1.0, 1.0)}[self.gripper]
        return out.astype(np.float32)

    def encode_states(self, states: np.ndarray) -> np.ndarray:
        """float32 [T, 8] hand states with xyz in the robot's axes (metres), the rest as recorded."""
        states = np.array(states, np.float32).reshape(-1, mw.STATE_DIM)
        states[:, :3] = self._to_stored_axes(states[:, :3])
        return states

    def command(self, standardized: np.ndarray) -> np.ndarray:
        """float64 [T, 4]: the per-physics-step simulator command (world frame, grip effort +1 = closed) that a
        standardized action of this dataset (declared axes and gripper applied, units as stored) stands for."""
        standardized = np.asarray(standardized, np.float64).reshape(-1, 7)
        out = np.empty((len(standardized), 4))
        metres = standardized[:, :3] / self.scale
        out[:, :3] = mw.to_world_xyz(metres) / (self.substeps * mw.ACTION_SCALE_M)
        out[:, 3] = np.where(standardized[:, 6] >= 0.5, -1.0, 1.0)
        return out

    # -- the declaration -----------------------------------------------------------------------------------
    def declaration(self) -> dict:
        """This robot's ``motionvla_dataset.json`` (data/declared.py): rate, axes and gripper declared; the units
        stated in ``notes`` (the standardization keeps them, as for OXE datasets)."""
        gripper = {"open1": {"range": [0, 1], "open": "high", "binarize": True},
                   "closed1": {"range": [0, 1], "open": "low", "binarize": True},
                   "effort": {"range": [-1, 1], "open": "low", "binarize": True}}[self.gripper]
        unit = {"m": "metres per step", "cm": "centimetres per step",
                "normalized": "velocity command in [-1, 1] (x 1 cm per physics step)"}[self.unit]
        return {
            "name": self.name, "format": "rlds", "versions": ["1.0.0"], "fps": self.control_hz,
            "image_key": "observation/image", "instruction_key": "language_instruction",
            "proprio_key": "observation/state",
            "action": {"key": "action", "encoding": "delta", "rotation": "none", "position_at": 0,
                       "gripper_at": 6, "axes": list(self.axes), "gripper": gripper},
            "state": {"key": "observation/state", "rotation": "none", "position_at": 0, "axes": list(self.axes)},
            "motion_signal": "states",
            "notes": f"Meta-World experts as a simulated robot: {self.control_hz:g} Hz, xyz in {unit}, axes "
                     f"{'/'.join(self.axes)}, gripper {self.gripper}",
        }


# The target tasks' convention: the registered metaworld_v3 dataset (10 Hz, metres, standard axes, 1 = open).
STANDARD = RobotConvention("metaworld_v3")

# Three source robots that disagree the way OXE datasets do (rate, unit, axes, gripper).
DISCREPANT: tuple[RobotConvention, ...] = (
    # 5 Hz, centimetres, Meta-World's own world axes (x right, y forward), 1 = closed
    RobotConvention("mw_robot_slow_cm", control_hz=5.0, unit="cm", axes=("y", "-x", "z"), gripper="closed1"),
    # 20 Hz, normalized velocity commands, standard axes, the grip effort (-1 open .. +1 closed)
    RobotConvention("mw_robot_fast_vel", control_hz=20.0, unit="normalized", axes=("x", "y", "z"), gripper="effort"),
    # 10 Hz, metres, axes (left, backward, up), 1 = open
    RobotConvention("mw_robot_m_left", control_hz=10.0, unit="m", axes=("-y", "x", "z"), gripper="open1"),
)


def assign(tasks: tuple[str, ...], robots: tuple[RobotConvention, ...] = DISCREPANT) -> dict[str, tuple[str, ...]]:
    """Source tasks dealt out to the robots in turn (each OXE dataset has its own tasks): {robot name: tasks};
    robots left without a task are left out."""
    out: dict[str, list[str]] = {r.name: [] for r in robots}
    for k, task in enumerate(tasks):
        out[robots[k % len(robots)].name].append(task)
    return {name: tuple(t) for name, t in out.items() if t}


def by_name(name: str) -> RobotConvention:
    for robot in (STANDARD, *DISCREPANT):
        if robot.name == name:
            return robot
    raise mw.SimError(f"unknown simulated robot {name!r}; known: {', '.join(r.name for r in (STANDARD, *DISCREPANT))}")
