"""Datasets declared by their users in a small JSON file, so their own robot data needs no package code.

A user puts ``motionvla_dataset.json`` beside the data (``DATA_DIR/NAME/motionvla_dataset.json``; for RLDS the
tfds versions live next to it in ``DATA_DIR/NAME/VERSION/``, for LeRobot ``DATA_DIR/NAME/meta/info.json``), or names
declaration files / directories in ``MOTIONVLA_DATASET_SPECS`` (``os.pathsep``-separated; a directory holds
``NAME.json``). ``registry.get(name, data_dir)`` then returns a ``DatasetSpec`` like any registered one, so stats,
inspect, the motion labeler and the grain pipeline use it unchanged.

The declaration states the action encoding (end-effector delta or absolute target, euler / quaternion /
axis-angle rotation, the gripper's range and which end is open, relative or to binarize) and the state layout.
The standardization is built from the registry's own helpers (``data.transforms``, ``spec.cat/ee_state``).
Every problem, in the file itself or against the dataset's own features (tfds ``features.json`` or LeRobot
``meta/info.json``), is one line naming the file and the key; all of them are reported together.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from motionvla_jax.data import lerobot
from motionvla_jax.data import transforms as tr
from motionvla_jax.data.rlds_layout import VERSION_PATTERN, rlds_feature
from motionvla_jax.data.spec import ACTION_DIMENSIONS, ALL, DatasetSpec, Standardized, cat, ee_state
from motionvla_jax.data.steps import StepTable

DECLARATION_FILE = "motionvla_dataset.json"
SEARCH_ENV = "MOTIONVLA_DATASET_SPECS"
FORMATS = ("rlds", "lerobot")
ENCODINGS = ("delta", "absolute")
ROTATIONS = {"euler": 3, "quaternion": 4, "axis_angle": 3, "none": 0}


class DeclarationError(ValueError):
    """A dataset declaration that is malformed or does not match the dataset: one line per problem."""

    def __init__(self, problems: list[str]):
        self.problems = list(problems)
        super().__init__("\n".join(self.problems))


@dataclasses.dataclass(frozen=True)
class GripperRule:
    """How the stored gripper value becomes the standard absolute command (1 = open, 0 = closed).

    ``relative``: +1/-1 commands (``open`` says which sign opens) through ``transforms.rel2abs_gripper``. Else the
    value is scaled from ``range`` to [0, 1] and clipped, inverted when ``open == "low"``, and with ``binarize``
    snapped to {0, 1} by ``transforms.binarize_gripper``.
    """

    open: str = "high"
    range: tuple[float, float] = (0.0, 1.0)
    binarize: bool = False
    relative: bool = False

    def apply(self, g: np.ndarray) -> np.ndarray:
        g = np.asarray(g, np.float32)
        if self.relative:  # rel2abs wants +1 = close
            return tr.rel2abs_gripper(-g if self.open == "high" else g)
        lo, hi = self.range
        g = np.clip((g - lo) / (hi - lo), 0.0, 1.0).astype(np.float32)
        if self.open == "low":
            g = tr.invert_gripper(g)
        return tr.binarize_gripper(g) if self.binarize else g


@dataclasses.dataclass(frozen=True)
class PoseLayout:
    """Where position, rotation (and, for actions, the gripper) sit in one stored vector."""

    key: str
    rotation: str = "euler"
    position_at: int = 0
    rotation_at: int = 3
    gripper_at: int | None = None
    # The stored xyz's axes as the standard frame's (+x forward, +y left, +z up): standard axis i is the stored
    # component axes[i] ("x", "y" or "z", optionally "-"): a robot recording (right, forward, up) declares
    # ("y", "-x", "z"). Positions only; a rotation is read as stored.
    axes: tuple[str, str, str] = ("x", "y", "z")

    @property
    def width(self) -> int:
        ends = [self.position_at + 3, self.rotation_at + ROTATIONS[self.rotation] if self.rotation != "none" else 0]
        if self.gripper_at is not None:
            ends.append(self.gripper_at + 1)
        return max(ends)

    def position(self, v: np.ndarray) -> np.ndarray:
        xyz = v[:, self.position_at:self.position_at + 3]
        if self.axes == ("x", "y", "z"):
            return xyz
        return np.stack([(-1.0 if a[0] == "-" else 1.0) * xyz[:, "xyz".index(a[-1])] for a in self.axes],
                        axis=1).astype(xyz.dtype)

    def euler(self, v: np.ndarray) -> np.ndarray:
        if self.rotation == "none":
            return np.zeros((len(v), 3), np.float32)
        r = v[:, self.rotation_at:self.rotation_at + ROTATIONS[self.rotation]]
        if self.rotation == "quaternion":
            return tr.euler_from_quaternion(r)
        if self.rotation == "axis_angle":
            return tr.euler_from_axis_angle(r)
        return r.astype(np.float32)


@dataclasses.dataclass(frozen=True)
class DeclaredStandardize:
    """The standardization a declaration describes (picklable, so grain workers can hold it)."""

    action: PoseLayout
    encoding: str
    gripper: GripperRule
    state: PoseLayout | None

    def __call__(self, steps: StepTable):
        a = _vector(steps, self.action)
        gripper = self.gripper.apply(a[:, self.action.gripper_at])[:, None]
        s = _vector(steps, self.state) if self.state is not None else None
        if self.encoding == "delta":
            actions = cat(self.action.position(a), self.action.euler(a), gripper)
        else:  # absolute target pose -> delta from the current state, rotation composed in the base frame
            if self.action.rotation == "none":  # position targets only: the orientation is not commanded
                d_rot = np.zeros((len(a), 3), np.float32)
            else:
                r_target = tr.matrix_from_euler(self.action.euler(a))
                r_state = tr.matrix_from_euler(self.state.euler(s))
                d_rot = tr.euler_from_matrix(r_target @ np.swapaxes(r_state, -1, -2))
            actions = cat(self.action.position(a) - self.state.position(s), d_rot, gripper)
        states = ee_state(self.state.position(s), self.state.euler(s), actions) if s is not None else None
        return Standardized(actions, states, ALL)


def _vector(steps: StepTable, layout: PoseLayout) -> np.ndarray:
    """[T, D] of a vector feature (whatever its length D >= the layout's width; checked on load)."""
    first = np.asarray(steps.raw(0, layout.key))
    return steps.array(layout.key, first.shape).reshape(len(steps), -1)


# --- parsing ------------------------------------------------------------------------------------------------

def _layout(problems: list[str], where: str, block: Any, *, is_action: bool) -> PoseLayout | None:
    if not isinstance(block, Mapping):
        problems.append(f"{where}: must be an object with at least 'key'")
        return None
    known = {"key", "rotation", "position_at", "rotation_at", "axes"} | (
        {"gripper_at", "encoding", "gripper"} if is_action else set())
    for extra in sorted(set(block) - known):
        problems.append(f"{where}.{extra}: unknown key (known: {', '.join(sorted(known))})")
    ok = True
    if not isinstance(block.get("key"), str) or not block.get("key"):
        problems.append(f"{where}.key: the feature path of the vector is required (a string)")
        ok = False
    rotation = block.get("rotation", "euler")
    if rotation not in ROTATIONS:
        problems.append(f"{where}.rotation: {rotation!r} is not one of {', '.join(ROTATIONS)}")
        ok = False
    ints = {}
    defaults = {"position_at": 0, "rotation_at": 3, "gripper_at": 6 if is_action else None}
    for name, default in defaults.items():
        value = block.get(name, default)
        if (value is not None or is_action) and (not isinstance(value, int) or isinstance(value, bool) or value < 0):
            problems.append(f"{where}.{name}: must be a non-negative integer index, got {value!r}")
            ok = False
        ints[name] = value
    if not is_action:
        ints.pop("gripper_at")
    axes = block.get("axes", ["x", "y", "z"])
    signed = {sign + a for a in "xyz" for sign in ("", "-")}
    if (not isinstance(axes, (list, tuple)) or len(axes) != 3
            or not all(isinstance(a, str) and a in signed for a in axes) or sorted(a[-1] for a in axes) != list("xyz")):
        problems.append(f"{where}.axes: the stored component of standard x, y, z (forward, left, up), each of x, y, z "
                        f"once with an optional '-', like [\"y\", \"-x\", \"z\"]; got {axes!r}")
        ok = False
    return PoseLayout(key=block["key"], rotation=rotation, axes=tuple(axes), **ints) if ok else None


def _gripper(problems: list[str], where: str, block: Any) -> GripperRule | None:
    if block is None:
        return GripperRule()
    if not isinstance(block, Mapping):
        problems.append(f"{where}: must be an object (open, range, binarize, relative)")
        return None
    for extra in sorted(set(block) - {"open", "range", "binarize", "relative"}):
        problems.append(f"{where}.{extra}: unknown key (known: binarize, open, range, relative)")
    before = len(problems)
    if block.get("open", "high") not in ("high", "low"):
        problems.append(f"{where}.open: 'high' (the larger value is open) or 'low', got {block.get('open')!r}")
    span = block.get("range", [0.0, 1.0])
    if (not isinstance(span, (list, tuple)) or len(span) != 2
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in span) or not span[0] < span[1]):
        problems.append(f"{where}.range: [low, high] with low < high, got {span!r}")
    for flag in ("binarize", "relative"):
        if not isinstance(block.get(flag, False), bool):
            problems.append(f"{where}.{flag}: true or false, got {block.get(flag)!r}")
    if len(problems) > before:
        return None
    return GripperRule(open=block.get("open", "high"), range=(float(span[0]), float(span[1])),
                       binarize=block.get("binarize", False), relative=block.get("relative", False))


_TOP_KEYS = {"name", "format", "versions", "fps", "image_key", "instruction_key", "action", "state",
             "motion_signal", "notes", "wrist_image_key", "proprio_key", "unused_action_dims"}


def parse(declaration: Mapping[str, Any], file: str | os.PathLike, *, expected_name: str | None = None):
    """A declaration dict -> ``DatasetSpec``; every problem is one line ``FILE: key: reason`` in one
    ``DeclarationError``."""
    f = str(file)
    problems: list[str] = []
    if not isinstance(declaration, Mapping):
        raise DeclarationError([f"{f}: must hold one JSON object"])
    for extra in sorted(set(declaration) - _TOP_KEYS):
        problems.append(f"{f}: {extra}: unknown key (known: {', '.join(sorted(_TOP_KEYS))})")
    name = declaration.get("name")
    if not isinstance(name, str) or not name or "/" in name or name.startswith("."):
        problems.append(f"{f}: name: a dataset name (no '/') is required, got {name!r}")
    elif expected_name is not None and name != expected_name:
        problems.append(f"{f}: name: declares {name!r} but was looked up as {expected_name!r}")
    source_format = declaration.get("format", "rlds")
    if source_format not in FORMATS:
        problems.append(f"{f}: format: {source_format!r} is not one of {', '.join(FORMATS)}")
    versions = declaration.get("versions", ["1.0.0"] if source_format == "rlds" else ["lerobot"])
    if not isinstance(versions, list) or not versions or not all(isinstance(v, str) for v in versions):
        problems.append(f"{f}: versions: a non-empty list of version strings like [\"1.0.0\"], got {versions!r}")
    elif source_format == "rlds":
        for v in versions:
            if not VERSION_PATTERN.fullmatch(v):
                problems.append(f"{f}: versions: {v!r} is not MAJOR.MINOR.PATCH")
    fps = declaration.get("fps")
    if not isinstance(fps, (int, float)) or isinstance(fps, bool) or not fps > 0:
        problems.append(f"{f}: fps: the control rate in Hz (a positive number) is required, got {fps!r}")
    image_key = declaration.get("image_key")
    if not isinstance(image_key, str) or not image_key:
        problems.append(f"{f}: image_key: the primary camera's feature path is required")
    optional_keys = {}
    for field in ("wrist_image_key", "proprio_key"):
        value = declaration.get(field)
        if value is not None and (not isinstance(value, str) or not value):
            problems.append(f"{f}: {field}: a feature path string, got {value!r}")
        optional_keys[field] = value if isinstance(value, str) and value else None
    instruction_key = declaration.get("instruction_key", "language_instruction" if source_format == "rlds" else "task")
    if not isinstance(instruction_key, str) or not instruction_key:
        problems.append(f"{f}: instruction_key: a feature path string, got {instruction_key!r}")
    action_block = declaration.get("action")
    action = _layout(problems, f"{f}: action", action_block, is_action=True)
    encoding = action_block.get("encoding", "delta") if isinstance(action_block, Mapping) else "delta"
    if encoding not in ENCODINGS:
        problems.append(f"{f}: action.encoding: {encoding!r} is not one of {', '.join(ENCODINGS)}")
    gripper = _gripper(problems, f"{f}: action.gripper",
                       action_block.get("gripper") if isinstance(action_block, Mapping) else None)
    state = None
    if declaration.get("state") is not None:
        state = _layout(problems, f"{f}: state", declaration["state"], is_action=False)
    if encoding == "absolute" and declaration.get("state") is None:
        problems.append(f"{f}: action.encoding: 'absolute' targets need a 'state' (the delta is target - state)")
    # The path labeler's speed floors are in m/s and rad/s: a declaration opts in to it (its state in metres and
    # radians) rather than getting it by default with units nobody stated.
    signal = declaration.get("motion_signal", "actions")
    if signal not in ("states", "actions"):
        problems.append(f"{f}: motion_signal: 'states' or 'actions', got {signal!r}")
    elif signal == "states" and declaration.get("state") is None:
        problems.append(f"{f}: motion_signal: 'states' needs a 'state' (the end-effector path to label)")
    unused = _unused_dims(problems, f, declaration.get("unused_action_dims", []), action)
    if problems:
        raise DeclarationError(problems)
    text = json.dumps(declaration, sort_keys=True)
    if source_format == "lerobot":  # the reader's source is part of what the statistics cache depends on
        import inspect

        text = inspect.getsource(lerobot) + text
    check = check_rlds_features if source_format == "rlds" else check_lerobot_features
    return DatasetSpec(name=name, versions=tuple(versions), fps=float(fps), image_key=image_key,
                       instruction_key=instruction_key,
                       standardize_fn=DeclaredStandardize(action, encoding, gripper, state),
                       action_encoding=f"EEF_{encoding.upper()}", notes=str(declaration.get("notes", "declared")),
                       motion_signal=signal, source_format=source_format, declaration=f, fingerprint=text,
                       check_features=check, unused_action_dims=unused, **optional_keys)


def _unused_dims(problems: list[str], f: str, names: Any, action: PoseLayout | None) -> tuple[int, ...]:
    """``unused_action_dims`` (standardized names such as ``["dz"]``) as indices; ``action.rotation: "none"``
    adds droll, dpitch and dyaw (zeros by construction)."""
    known = ACTION_DIMENSIONS[:6]  # the gripper is never normalized
    if not isinstance(names, list) or not all(isinstance(n, str) and n in known for n in names):
        problems.append(f"{f}: unused_action_dims: a list of the standardized action dimensions the robot never "
                        f"commands, from {', '.join(known)}; got {names!r}")
        return ()
    unused = {known.index(n) for n in names}
    if action is not None and action.rotation == "none":
        unused |= {3, 4, 5}
    return tuple(sorted(unused))


def load(path: str | os.PathLike, *, expected_name: str | None = None):
    """Read and parse one declaration file."""
    path = Path(path)
    try:
        declaration = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as err:
        raise DeclarationError([f"{path}: cannot read ({err})"]) from None
    except json.JSONDecodeError as err:
        raise DeclarationError([f"{path}: not valid JSON: {err}"]) from None
    return parse(declaration, path, expected_name=expected_name)


def candidates(name: str, data_dir: str | os.PathLike | None) -> list[Path]:
    """Where a declaration of ``name`` may be: beside the data first, then the ``MOTIONVLA_DATASET_SPECS`` entries."""
    out = []
    if data_dir:
        out.append(Path(data_dir) / name / DECLARATION_FILE)
    for entry in filter(None, os.environ.get(SEARCH_ENV, "").split(os.pathsep)):
        entry = Path(entry)
        out.extend([entry / f"{name}.json", entry / name / DECLARATION_FILE] if entry.is_dir() else [entry])
    return out


def find(name: str, data_dir: str | os.PathLike | None = None):
    """The declared ``DatasetSpec`` of ``name``, or None when no declaration names it."""
    if not name or "/" in name or name.startswith("."):
        return None
    for path in candidates(name, data_dir):
        if path.is_file():
            if path.name == DECLARATION_FILE or path.stem == name:
                return load(path, expected_name=name)
            try:  # a file named in the env var declares whichever name it holds
                declared = json.loads(path.read_text()).get("name")
            except (OSError, ValueError, AttributeError):
                raise DeclarationError([f"{path}: not a readable JSON declaration"]) from None
            if declared == name:
                return load(path, expected_name=name)
    return None


# --- checks against the dataset's own features --------------------------------------------------------------

def _check(spec, file: str, lookup: Callable[[str], tuple[str, tuple[int, ...]] | None]) -> None:
    """Shared checks; ``lookup(key) -> (kind, shape)`` with kind in image / text / number / other, None if absent."""
    fn = spec.standardize_fn
    problems = []

    def need(key: str, kinds: tuple[str, ...], what: str, width: int | None = None):
        found = lookup(key)
        if found is None:
            problems.append(f"{file}: {key}: declared as the {what} but the dataset has no such feature")
            return
        kind, shape = found
        if kind not in kinds:
            problems.append(f"{file}: {key}: declared as the {what} but the dataset stores {kind} {list(shape)}")
        elif width is not None and (len(shape) > 1 or int(np.prod(shape)) < width):
            problems.append(f"{file}: {key}: the {what} layout needs a vector of at least {width} values, "
                            f"the dataset stores shape {list(shape)}")

    need(spec.image_key, ("image",), "image (image_key)")
    if spec.wrist_image_key is not None:
        need(spec.wrist_image_key, ("image",), "wrist camera (wrist_image_key)")
    if spec.proprio_key is not None:
        need(spec.proprio_key, ("number",), "proprio state (proprio_key)", 1)
    need(spec.instruction_key, ("text",), "instruction (instruction_key)")
    need(fn.action.key, ("number",), "action", fn.action.width)
    if fn.state is not None:
        need(fn.state.key, ("number",), "state", fn.state.width)
    if problems:
        raise DeclarationError([f"{line} (declaration {spec.declaration})" for line in problems])


def check_rlds_features(spec, features, file: str | os.PathLike) -> None:
    """Checks a declaration against a tfds dataset's ``FeaturesDict`` (its ``features.json``)."""
    _check(spec, str(file), lambda key: rlds_feature(features, key))


def check_lerobot_features(spec, features: Mapping[str, Any], file: str | os.PathLike) -> None:
    """Checks a declaration against the ``features`` of a LeRobot ``meta/info.json`` (the task text is
    ``task``, read from ``meta/tasks.parquet``)."""

    def lookup(key: str):
        if key == "task":
            return "text", ()
        feature = features.get(key)
        if not isinstance(feature, Mapping):
            return None
        dtype, shape = feature.get("dtype"), tuple(feature.get("shape") or ())
        if dtype in ("video", "image"):
            return "image", shape
        if dtype == "string":
            return "text", shape
        if isinstance(dtype, str) and dtype.startswith(("float", "int", "uint")):
            return "number", shape
        return str(dtype), shape

    _check(spec, str(file), lookup)
