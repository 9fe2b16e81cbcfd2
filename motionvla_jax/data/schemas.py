"""Raw RLDS feature schemas of the registered datasets, as their public releases declare them.

Sources: the TFDS catalog pages and OpenVLA's loaders (see /work/shared/docs/oxe_schemas.json and
SIMULATORS_AND_DATA.md §5.3). Leaves are small tuples so this module needs no tfds import:
``("image", (H, W, 3))`` (JPEG), ``("tensor", shape, dtype)``, ``("scalar", dtype)``, ``("text",)``.
``to_tfds_features`` turns a schema into a ``tfds.features.FeaturesDict``.
"""

from __future__ import annotations

from typing import Any

EMBED = ("tensor", (512,), "float32")
TEXT = ("text",)
F32 = ("scalar", "float32")
BOOL = ("scalar", "bool")
_COMMON = {"is_first": BOOL, "is_last": BOOL, "is_terminal": BOOL, "reward": F32}


def _img(h: int, w: int) -> tuple:
    return ("image", (h, w, 3))


def _vec(n: int, dtype: str = "float32") -> tuple:
    return ("tensor", (n,), dtype)


def _oxe_native(action: dict, observation: dict) -> dict:
    observation = {**observation, "natural_language_embedding": EMBED, "natural_language_instruction": TEXT}
    return {"steps": {**_COMMON, "action": action, "observation": observation}}


def _external(action_dim: int, observation: dict, *, embedding: bool = True, step_extra: dict | None = None,
              metadata: dict | None = None) -> dict:
    step = {**_COMMON, "action": _vec(action_dim), "discount": F32, "language_instruction": TEXT,
            "observation": observation, **(step_extra or {})}
    if embedding:
        step["language_embedding"] = EMBED
    return {"steps": step, "episode_metadata": {"file_path": TEXT, **(metadata or {})}}


def metaworld_schema(image_size: int = 128) -> dict[str, Any]:
    """Self-generated Meta-World v3 demonstrations (``motionvla sim generate metaworld``): a converted-externally
    style release with the 7-D action already standardized, hand state (xyz, quaternion xyzw in the standard frame,
    finger opening), the raw 39-D observation, and per-episode task, initial state, success step and rates."""
    return _external(7, {"image": _img(image_size, image_size), "state": _vec(8), "full_state": _vec(39)},
                     embedding=False,
                     metadata={"task": TEXT, "init_seed": ("scalar", "int32"), "init_index": ("scalar", "int32"),
                               "success_substep": ("scalar", "int32"), "control_hz": F32, "sim_hz": F32})


_LIBERO = _external(7, {"image": _img(256, 256), "wrist_image": _img(256, 256), "state": _vec(8),
                        "joint_state": _vec(7)}, embedding=False)

RAW_SCHEMAS: dict[str, dict[str, Any]] = {
    "furniture_bench_dataset_converted_externally_to_rlds": _external(
        8, {"image": _img(224, 224), "wrist_image": _img(224, 224), "state": _vec(35)},
        step_extra={"skill_completion": F32}, metadata={"furniture": TEXT, "initial_randomness": TEXT}),
    "jaco_play": _oxe_native(
        {"world_vector": _vec(3), "gripper_closedness_action": _vec(1), "terminate_episode": _vec(3, "int32")},
        {"image": _img(224, 224), "image_wrist": _img(224, 224), "end_effector_cartesian_pos": _vec(7),
         "end_effector_cartesian_velocity": _vec(6), "joint_pos": _vec(8)}),
    "taco_play": _oxe_native(
        {"actions": _vec(7), "rel_actions_world": _vec(7), "rel_actions_gripper": _vec(7), "terminate_episode": F32},
        {"rgb_static": _img(150, 200), "rgb_gripper": _img(84, 84), "depth_static": ("tensor", (150, 200), "float32"),
         "depth_gripper": ("tensor", (84, 84), "float32"), "robot_obs": _vec(15),
         "structured_language_instruction": TEXT}),
    "viola": _oxe_native(
        {"world_vector": _vec(3), "rotation_delta": _vec(3), "gripper_closedness_action": F32,
         "terminate_episode": F32},
        {"agentview_rgb": _img(224, 224), "eye_in_hand_rgb": _img(224, 224), "ee_states": _vec(16),
         "gripper_states": _vec(1), "joint_states": _vec(7)}),
    "berkeley_autolab_ur5": _oxe_native(
        {"world_vector": _vec(3), "rotation_delta": _vec(3), "gripper_closedness_action": F32,
         "terminate_episode": F32},
        {"image": _img(480, 640), "hand_image": _img(480, 640),
         "image_with_depth": ("tensor", (480, 640, 1), "float32"), "robot_state": _vec(15)}),
    "stanford_hydra_dataset_converted_externally_to_rlds": _external(
        7, {"image": _img(240, 320), "wrist_image": _img(240, 320), "state": _vec(27)}),
    "austin_sailor_dataset_converted_externally_to_rlds": _external(
        7, {"image": _img(128, 128), "wrist_image": _img(128, 128), "state": _vec(8), "state_ee": _vec(16),
            "state_gripper": _vec(1), "state_joint": _vec(7)}),
    **{f"libero_{suite}_no_noops": _LIBERO for suite in ("spatial", "object", "goal", "10")},
    "bridge_orig": _external(
        7, {f"image_{i}": _img(256, 256) for i in range(4)} | {"state": _vec(7)},
        metadata={"episode_id": ("scalar", "int32"), **{f"has_image_{i}": BOOL for i in range(4)},
                  "has_language": BOOL}),
    "metaworld_v3": metaworld_schema(128),
}

# Splits of the real releases; fixtures write each (the first one gets the requested number of episodes).
RAW_SPLITS: dict[str, tuple[str, ...]] = {name: ("train",) for name in RAW_SCHEMAS}
RAW_SPLITS.update({"jaco_play": ("train", "test"), "taco_play": ("train", "test"), "viola": ("train", "test"),
                   "bridge_orig": ("train", "val")})


def to_tfds_features(schema: dict[str, Any]):
    """A schema dict -> ``tfds.features.FeaturesDict`` (``steps`` becomes a ``tfds.features.Dataset``)."""
    import numpy as np
    import tensorflow_datasets as tfds

    def leaf(spec: tuple):
        kind = spec[0]
        if kind == "image":
            return tfds.features.Image(shape=spec[1], dtype=np.uint8, encoding_format="jpeg")
        if kind == "tensor":
            return tfds.features.Tensor(shape=spec[1], dtype=np.dtype(spec[2]))
        if kind == "scalar":
            return tfds.features.Scalar(dtype=np.dtype(spec[1]))
        if kind == "text":
            return tfds.features.Text()
        raise ValueError(f"unknown schema leaf {spec!r}")

    def node(value):
        if isinstance(value, dict):
            return tfds.features.FeaturesDict({k: node(v) for k, v in value.items()})
        return leaf(value)

    top = {key: node(value) for key, value in schema.items() if key != "steps"}
    top["steps"] = tfds.features.Dataset({k: node(v) for k, v in schema["steps"].items()})
    return tfds.features.FeaturesDict(top)
