"""The server's word about the observation a checkpoint was trained on, and the refusal of requests that do not fit.

Why: a client outside the repository must feed the policy what training saw (camera, frame size before the
policy's crop and resize, orientation, the JPEG round trip) and map its actions into the environment exactly as the
data were recorded; without this it has to read code. ``observation_metadata`` is the ``"observation"`` entry of the
metadata frame: the facts the training run read from the data (``train.data_facts``, in the checkpoint's assets)
for the ``unnorm_key`` dataset, plus the conventions of the simulators the project evaluates in (LIBERO, Meta-World:
orientation, episode length, action -> environment command). ``check_request`` refuses what cannot be this
checkpoint's robot: a request naming another dataset (``"unnorm_key"``, as OpenVLA clients send it) or a state
vector of another width than the dataset records.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

UNNORM_KEY = "unnorm_key"  # optional request key: the dataset (robot) the client means

# Meta-World's conventions as sim/metaworld_env.py defines them (tests/test_faults_server.py checks these values
# against it; the policy room may not import sim, which comes after it).
METAWORLD_SUBSTEPS = 8
METAWORLD_ACTION_SCALE_M = 0.01
METAWORLD_MAX_POLICY_STEPS = 63  # ceil(500 physics steps / 8)


class RequestMismatchError(ValueError):
    """A request whose observation is not of this checkpoint's robot or dataset; the message names the key."""


def _libero(name: str) -> dict[str, Any]:
    from motionvla_client.libero import CONTROL_HZ, SUITES

    suite = name.removesuffix("_no_noops")
    return {
        "simulator": "LIBERO",
        "flipped": True,
        "orientation": "the training frames are the LIBERO renderer's frames rotated 180 deg (both axes flipped): "
                       "rotate the env's agentview (and wrist) image the same way before sending it",
        "episode_max_steps": SUITES[suite].max_steps if suite in SUITES else None,
        "episode": "policy steps after 10 settle steps of [0, 0, 0, 0, 0, 0, -1] (OpenVLA run_libero_eval.py)",
        "action_to_env": {
            "per_step": "one action per env step at %g Hz" % CONTROL_HZ,
            "xyz": "action[0:3] as is (OSC delta, the robot base frame)",
            "rotation": "action[3:6] as is (axis-angle delta)",
            "gripper": "env = -sign(2 * action[6] - 1): -1 opens, +1 closes",
        },
    }


def _metaworld(facts: Mapping[str, Any]) -> dict[str, Any]:
    camera = (facts.get("generation") or {}).get("camera") or {}
    named = camera.get("name")
    substeps, scale = METAWORLD_SUBSTEPS, METAWORLD_ACTION_SCALE_M
    return {
        "simulator": "Meta-World v3",
        "flipped": bool(named),
        "orientation": (f"MuJoCo renders named camera {named!r} upside down; the training frames are its rows "
                        "reversed (upright)") if named else
                       "upright as MuJoCo's free camera renders them (no flip)",
        "episode_max_steps": METAWORLD_MAX_POLICY_STEPS,
        "episode": f"policy steps; each covers {substeps} physics steps of Meta-World's 500-step limit",
        "action_to_env": {
            "per_step": f"apply the command below on each of {substeps} physics steps (80 Hz physics, 10 Hz policy)",
            "xyz": f"command[0:3] = clip((-action[1], action[0], action[2]) / ({substeps} * {scale}), -1, 1): the "
                   "standard frame (+x forward, +y left, +z up) -> Meta-World's world frame",
            "rotation": "action[3:6] unused (Meta-World cannot rotate the hand)",
            "gripper": "command[3] = -1 (open) if action[6] >= 0.5 else +1 (close)",
        },
    }


def environment(name: str, facts: Mapping[str, Any]) -> dict[str, Any]:
    """The simulator conventions of dataset ``name`` where the project knows them, else ``{"simulator": None}``."""
    if name.startswith("libero_"):
        return _libero(name)
    if name.startswith("metaworld"):
        return _metaworld(facts)
    return {"simulator": None, "flipped": None, "episode_max_steps": None,
            "action_to_env": "the dataset's own action space after standardization (docs/CONTRACTS.md)"}


def observation_metadata(policy, recorded: Mapping[str, Any] | None) -> dict[str, Any]:
    """The ``"observation"`` entry of the metadata frame for ``policy``'s ``unnorm_key`` dataset."""
    key = policy.unnorm_key
    facts = dict((recorded or {}).get(key) or {})
    out: dict[str, Any] = {
        "dataset": key,
        "recorded": bool(facts) and "unreadable" not in facts,
        "camera": facts.get("camera"),
        "camera_pose": (facts.get("generation") or {}).get("camera"),
        "wrist_camera": facts.get("wrist_camera") if policy.wrist_camera else None,
        "render_size": facts.get("render_size"),
        "wrist_render_size": facts.get("wrist_render_size") if policy.wrist_camera else None,
        "encoding": facts.get("encoding"),
        "jpeg_quality": facts.get("jpeg_quality"),
        "server_preprocessing": ("centre crop of area %g, then Lanczos resize to %d px" % (policy.crop_scale,
                                 policy.image_size)) if policy.center_crop else
                                "Lanczos resize of the whole frame to %d px" % policy.image_size,
        "state_dim": state_width(policy),
        "description": facts.get("description"),
    }
    if "unreadable" in facts:
        out["unreadable"] = facts["unreadable"]
    out.update(environment(key, facts))
    return out


def state_width(policy) -> int | None:
    """The width of the state vector of the ``unnorm_key`` dataset: the model's, else its statistics' (None if the
    checkpoint records no state)."""
    if policy.state_dim:
        return int(policy.state_dim)
    entry = policy.statistics.get(policy.unnorm_key)
    state = entry.get("state") if isinstance(entry, Mapping) else None
    if isinstance(state, Mapping) and "q01" in state:
        return int(np.asarray(state["q01"]).size)
    return None


def check_request(policy, obj: Mapping[str, Any], state) -> None:
    """``RequestMismatchError`` for a request that names another dataset than the one served, or sends a state of
    another width than that dataset records."""
    if UNNORM_KEY in obj and obj[UNNORM_KEY] is not None:
        value = obj[UNNORM_KEY]
        if isinstance(value, bytes):
            value = value.decode("utf-8", "replace")
        known = sorted(policy.statistics)
        if not isinstance(value, str):
            raise RequestMismatchError(f"{UNNORM_KEY!r} must be a dataset name (str), got {type(value).__name__}")
        if value != policy.unnorm_key:
            held = (f"the checkpoint also holds {value!r}: start a server with --unnorm-key {value}"
                    if value in policy.statistics else f"the checkpoint knows {known}")
            raise RequestMismatchError(f"{UNNORM_KEY!r} {value!r} does not fit this server, which serves "
                                   f"{policy.unnorm_key!r} ({held}); the observation is of another robot or dataset")
    width = state_width(policy)  # a model with a state token checks the state itself (Policy.prepare_state)
    if state is not None and not policy.state_dim and width is not None and np.asarray(state).size != width:
        raise RequestMismatchError(f"'observation/state' has {np.asarray(state).size} values; dataset "
                               f"{policy.unnorm_key!r} of this checkpoint records {width}-D states (another robot's "
                               f"state?)")
