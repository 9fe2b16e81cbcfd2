"""The dataset registry: per dataset, its release versions, control frequency, keys and one standardization function.

A standardization function maps a raw episode (as tfds stores it) to 7-D end-effector actions
``(dxyz, drpy, gripper 1=open/0=closed)``, the end-effector state used for motion labels (or ``None``), and the range
of steps kept. Conventions follow OpenVLA's ``oxe/transforms.py`` (REFERENCE_ALGORITHMS.md §2.5, §4.2).
"""

from __future__ import annotations

import numpy as np

from motionvla_jax.data import transforms as tr
from motionvla_jax.data.errors import UnknownDatasetError
from motionvla_jax.data.spec import ALL, DatasetSpec, Standardized, StandardizeFn  # noqa: F401  (re-exported)
from motionvla_jax.data.spec import cat as _cat
from motionvla_jax.data.spec import ee_state as _state
from motionvla_jax.data.steps import StepTable


# --- Open X-Embodiment, "RT-1 style" (action is a dict, instruction in the observation) -----------------------

def standardize_jaco_play(steps: StepTable) -> Standardized:
    # No rotation actions: zeros, which min == max then normalizes to 0. Gripper is relative (+1 close).
    wv = steps.array("action/world_vector", (3,))
    gripper = tr.rel2abs_gripper(steps.array("action/gripper_closedness_action", (1,))[:, 0])
    actions = _cat(wv, np.zeros_like(wv), gripper)
    pose = steps.array("observation/end_effector_cartesian_pos", (7,))  # xyz + quaternion (x, y, z, w)
    return Standardized(actions, _state(pose[:, :3], tr.euler_from_quaternion(pose[:, 3:7]), actions), ALL)


def standardize_taco_play(steps: StepTable) -> Standardized:
    # rel_actions_world is the base-frame relative action; its gripper is +1 open / -1 close, so clip to {0, 1}.
    rel = steps.array("action/rel_actions_world", (7,))
    actions = _cat(rel[:, :6], np.clip(rel[:, 6:7], 0, 1))
    obs = steps.array("observation/robot_obs", (15,))  # EE pos 3, EE euler 3, width, joints 7, gripper action
    return Standardized(actions, _state(obs[:, :3], obs[:, 3:6], actions), ALL)


def standardize_viola(steps: StepTable) -> Standardized:
    g = steps.array("action/gripper_closedness_action", ())
    actions = _cat(steps.array("action/world_vector", (3,)), steps.array("action/rotation_delta", (3,)),
                   tr.invert_gripper(np.clip(g, 0, 1)))
    # ee_states is a 4x4 homogeneous pose stored column-major (libfranka O_T_EE order).
    pose = steps.array("observation/ee_states", (16,)).reshape(-1, 4, 4).transpose(0, 2, 1)
    return Standardized(actions, _state(pose[:, :3, 3], tr.euler_from_matrix(pose[:, :3, :3]), actions), ALL)


def standardize_berkeley_autolab_ur5(steps: StepTable) -> Standardized:
    g = steps.array("action/gripper_closedness_action", ())
    actions = _cat(steps.array("action/world_vector", (3,)), steps.array("action/rotation_delta", (3,)),
                   tr.rel2abs_gripper(g))
    robot = steps.array("observation/robot_state", (15,))  # joints 6, EE xyz 3, EE quaternion 4, gripper, ...
    return Standardized(actions, _state(robot[:, 6:9], tr.euler_from_quaternion(robot[:, 9:13]), actions), ALL)


# --- Open X-Embodiment "converted externally" (flat action tensor, step-level instruction) ----------------------

def standardize_furniture_bench(steps: StepTable) -> Standardized:
    a = steps.array("action", (8,))  # dxyz, delta quaternion (x, y, z, w), gripper (+1 close)
    actions = _cat(a[:, :3], tr.euler_from_quaternion(a[:, 3:7]), tr.invert_gripper(np.clip(a[:, 7:8], 0, 1)))
    state = steps.array("observation/state", (35,))  # ee_pos 3, ee_quat 4, ... (furniture_bench ROBOT_STATE_DIMS)
    return Standardized(actions, _state(state[:, :3], tr.euler_from_quaternion(state[:, 3:7]), actions), ALL)


def standardize_stanford_hydra(steps: StepTable) -> Standardized:
    a = steps.array("action", (7,))  # dxyz, d-euler, gripper (1 = close)
    actions = _cat(a[:, :6], tr.invert_gripper(a[:, 6:7]))
    state = steps.array("observation/state", (27,))  # EE pos 3, EE quat 4, EE euler 3, joints 7, vel 7, grip 3
    return Standardized(actions, _state(state[:, :3], state[:, 7:10], actions), ALL)


def standardize_austin_sailor(steps: StepTable) -> Standardized:
    a = steps.array("action", (7,))  # dxyz, drot, gripper (+1 close)
    actions = _cat(a[:, :6], tr.invert_gripper(np.clip(a[:, 6:7], 0, 1)))
    state = steps.array("observation/state", (8,))  # EE pos 3, EE quaternion (x, y, z, w), gripper
    return Standardized(actions, _state(state[:, :3], tr.euler_from_quaternion(state[:, 3:7]), actions), ALL)


# --- LIBERO (OpenVLA's no-op-filtered RLDS) and BridgeData V2 -----------------------------------------------------

def standardize_libero(steps: StepTable) -> Standardized:
    a = steps.array("action", (7,))  # OSC delta (axis-angle rotation delta), gripper -1 open / +1 close
    actions = _cat(a[:, :6], tr.invert_gripper(np.clip(a[:, 6:7], 0, 1)))
    state = steps.array("observation/state", (8,))  # EE pos 3, EE axis-angle 3, finger qpos 2
    return Standardized(actions, _state(state[:, :3], tr.euler_from_axis_angle(state[:, 3:6]), actions), ALL)


def standardize_bridge_orig(steps: StepTable) -> Standardized:
    # Step 0 has an all-zero action: drop it. xyz/rpy are relabelled as reached-state deltas state[t+1] - state[t],
    # which leaves the last step without a target: drop it too (OpenVLA's relabel_bridge_actions).
    a = steps.array("action", (7,))[1:]
    state = steps.array("observation/state", (7,))[1:]  # x, y, z, roll, pitch, yaw, gripper
    if len(a) < 2:
        return Standardized(np.zeros((0, 7), np.float32), None, slice(1, 1))
    gripper = tr.binarize_gripper(a[:, 6])
    actions = _cat(state[1:, :6] - state[:-1, :6], gripper[:-1])
    return Standardized(actions, _state(state[:-1, :3], state[:-1, 3:6], actions), slice(1, len(steps) - 1))


def _spec(name, version, fps, image_key, instruction_key, fn, notes="", motion_signal="states", *, wrist=None,
          proprio=None, unused=()):
    return DatasetSpec(name=name, versions=(version,), fps=fps, image_key=image_key, instruction_key=instruction_key,
                       standardize_fn=fn, notes=notes, motion_signal=motion_signal, wrist_image_key=wrist,
                       proprio_key=proprio, unused_action_dims=tuple(unused))


NO_ROTATION = (3, 4, 5)  # droll, dpitch, dyaw: unused by an arm that only commands xyz and the gripper


_OXE_INSTRUCTION = "observation/natural_language_instruction"
_SPECS = [
    _spec("furniture_bench_dataset_converted_externally_to_rlds", "0.1.0", 10, "observation/image",
          "language_instruction", standardize_furniture_bench, "delta quaternion -> euler; gripper clip + invert",
          wrist="observation/wrist_image", proprio="observation/state"),
    _spec("jaco_play", "0.1.0", 10, "observation/image", _OXE_INSTRUCTION, standardize_jaco_play,
          "no rotation action (zeros); relative gripper -> absolute", wrist="observation/image_wrist",
          proprio="observation/end_effector_cartesian_pos", unused=NO_ROTATION),
    _spec("taco_play", "0.1.0", 15, "observation/rgb_static", _OXE_INSTRUCTION, standardize_taco_play,
          "rel_actions_world; gripper clip to [0, 1]", wrist="observation/rgb_gripper", proprio="observation/robot_obs"),
    _spec("viola", "0.1.0", 20, "observation/agentview_rgb", _OXE_INSTRUCTION, standardize_viola,
          "gripper clip + invert; state from the 4x4 EE pose", wrist="observation/eye_in_hand_rgb"),
    _spec("berkeley_autolab_ur5", "0.1.0", 5, "observation/image", _OXE_INSTRUCTION, standardize_berkeley_autolab_ur5,
          "relative gripper -> absolute", wrist="observation/hand_image", proprio="observation/robot_state"),
    _spec("stanford_hydra_dataset_converted_externally_to_rlds", "0.1.0", 10, "observation/image",
          "language_instruction", standardize_stanford_hydra, "gripper invert", wrist="observation/wrist_image",
          proprio="observation/state"),
    _spec("austin_sailor_dataset_converted_externally_to_rlds", "0.1.0", 20, "observation/image",
          "language_instruction", standardize_austin_sailor, "gripper clip + invert", wrist="observation/wrist_image",
          proprio="observation/state"),
    *[_spec(f"libero_{suite}_no_noops", "1.0.0", 20, "observation/image", "language_instruction", standardize_libero,
            "gripper clip + invert; state orientation is axis-angle -> euler; images rotated 180 deg",
            wrist="observation/wrist_image", proprio="observation/state")
      for suite in ("spatial", "object", "goal", "10")],
    _spec("bridge_orig", "1.0.0", 5, "observation/image_0", "language_instruction", standardize_bridge_orig,
          "drop first step; binarize gripper; xyz/rpy relabelled from state deltas; drop last step",
          motion_signal="actions", proprio="observation/state"),  # its actions are state[t+1] - state[t]: the last kept step keeps its motion
]
_REGISTRY: dict[str, DatasetSpec] = {spec.name: spec for spec in _SPECS}


# --- Self-generated simulator data (motionvla sim generate metaworld) -------------------------------------------

def standardize_metaworld(steps: StepTable) -> Standardized:
    # Written already standardized (sim/metaworld_env.py): xyz metres in the standard frame, zero rotation,
    # gripper 1 = open, at 10 Hz. State: hand xyz, hand quaternion (x, y, z, w), finger opening. The hand cannot
    # be rotated (no rotation action); its quaternion only records a few degrees of physical wobble, which would
    # read as tilt/rotate motion, so the standardized state keeps the position and zero orientation.
    actions = steps.array("action", (7,))
    state = steps.array("observation/state", (8,))
    return Standardized(actions, _state(state[:, :3], np.zeros((len(state), 3), np.float32), actions), ALL)


_REGISTRY["metaworld_v3"] = _spec("metaworld_v3", "1.0.0", 10, "observation/image", "language_instruction",
                                  standardize_metaworld, "Meta-World scripted experts, 80 Hz physics at 10 Hz",
                                  proprio="observation/state", unused=NO_ROTATION)


def names() -> tuple[str, ...]:
    """Registered dataset names, in registry order."""
    return tuple(_REGISTRY)


def get(name: str, data_dir: str | None = None) -> DatasetSpec:
    """The spec of a registered dataset, else of a declared one (``DATA_DIR/NAME/motionvla_dataset.json`` or
    ``MOTIONVLA_DATASET_SPECS``, see data/declared.py); ``UnknownDatasetError`` (a ValueError) lists the known names."""
    if name in _REGISTRY:
        return _REGISTRY[name]
    from motionvla_jax.data import declared

    spec = declared.find(name, data_dir)
    if spec is not None:
        return spec
    where = " or ".join(str(p) for p in declared.candidates(name, data_dir)) or f"DATA_DIR/{name}/motionvla_dataset.json"
    raise UnknownDatasetError(f"unknown dataset {name!r}; registered: {', '.join(_REGISTRY)}; no declaration at "
                              f"{where} (docs/own_data.md)")
