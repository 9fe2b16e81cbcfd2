"""Weight conversion between Hugging Face checkpoints and our NNX models.

One module per HF kind (``qwen2``, ``siglip``, ``dinov2``), each exposing ``matches(config_json)``,
``config_from_hf(config_json)``, ``import_hf(hf_dir) -> (config, nnx.State)`` and
``verify(hf_dir) -> max_abs_diff``. This package also writes and reads the converted result: an orbax
params checkpoint plus a JSON file naming the kind and our config.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import os
from typing import Any

KIND_MODULES = {
    "qwen2": "motionvla_jax.convert.qwen2",
    "siglip": "motionvla_jax.convert.siglip",
    "dinov2": "motionvla_jax.convert.dinov2",
}
PARAMS_DIR = "params"
CONFIG_FILE = "model_config.json"


class UnknownCheckpointKindError(ValueError):
    """An HF config.json that none of the converters recognises."""


class OutputExistsError(ValueError):
    """An output directory that already holds a converted checkpoint."""


class ConvertedCheckpointError(ValueError):
    """A converted checkpoint whose ``params/`` cannot be restored (truncated, missing or damaged orbax files)."""


def kind_module(kind: str):
    if kind not in KIND_MODULES:
        raise UnknownCheckpointKindError(f"unknown checkpoint kind {kind!r}; known: {sorted(KIND_MODULES)}")
    return importlib.import_module(KIND_MODULES[kind])


def detect_kind(hf_config: dict, *, source: str = "config.json") -> str:
    """The kind whose module ``matches`` the config; modules not yet available are skipped. A config that a
    module knows and refuses (its ``refusal(config)``) is refused with that module's reason."""
    if not isinstance(hf_config, dict):
        raise UnknownCheckpointKindError(f"{source}: expected a JSON object, got {type(hf_config).__name__}")
    for kind, module_name in KIND_MODULES.items():
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as err:
            if err.name == module_name:
                continue
            raise
        if module.matches(hf_config):
            return kind
        reason = getattr(module, "refusal", lambda _: None)(hf_config)
        if reason:
            raise UnknownCheckpointKindError(f"{source}: {reason}")
    raise UnknownCheckpointKindError(
        f"{source}: model_type {hf_config.get('model_type')!r} / architectures {hf_config.get('architectures')} "
        f"matches none of {sorted(KIND_MODULES)}"
    )


def save_converted(out_dir: str | os.PathLike, kind: str, config: Any, state: Any, *, source: str = "") -> str:
    """Write ``state`` as an orbax params checkpoint under ``out_dir/params`` and our config as JSON."""
    import orbax.checkpoint as ocp
    from flax import nnx

    from motionvla_jax import atomic

    out_dir = os.path.abspath(os.fspath(out_dir))
    if os.path.exists(out_dir) and not os.path.isdir(out_dir):
        raise atomic.OutputError(f"cannot write {out_dir}: it exists and is not a directory")
    try:
        os.makedirs(out_dir, exist_ok=True)
    except OSError as err:
        raise atomic.output_error(out_dir, err) from None
    params_dir = os.path.join(out_dir, PARAMS_DIR)
    config_path = os.path.join(out_dir, CONFIG_FILE)
    if os.path.exists(params_dir):
        if os.path.exists(config_path):
            raise OutputExistsError(f"{params_dir} already exists; choose an empty --out directory")
        # model_config.json is written last: params without it are what an interrupted import left. Replace them.
        import shutil

        shutil.rmtree(params_dir)
    checkpointer = ocp.StandardCheckpointer()
    try:
        checkpointer.save(params_dir, nnx.to_pure_dict(state))
        checkpointer.wait_until_finished()
    except OSError as err:
        raise atomic.output_error(params_dir, err) from None
    except ValueError:
        raise
    except Exception as err:  # noqa: BLE001 - orbax/tensorstore wrap disk errors in their own types
        raise atomic.OutputError(f"cannot write {params_dir}: {type(err).__name__}: "
                                 f"{str(err).splitlines()[0][:300] if str(err) else ''}") from None
    atomic.write_text(config_path, json.dumps({"kind": kind, "source": source,
                                               "config": dataclasses.asdict(config)}, indent=2))
    return out_dir


def read_finite_json(path: str | os.PathLike):
    """A model config JSON file; invalid JSON, ``NaN``, ``Infinity`` and numbers beyond float range (``1e999``) are
    one ``ValueError`` naming the file: a ``rope_theta`` or an ``eps`` of inf passes ``> 0`` and would convert (or
    load) silently wrong."""
    import math

    def non_finite(token: str):
        raise ValueError(f"{path}: holds {token}, not a finite number (no model setting can be NaN or infinite)")

    def finite(token: str) -> float:
        value = float(token)
        return value if math.isfinite(value) else non_finite(token)

    try:
        with open(path, encoding="utf-8") as fh:
            return json.load(fh, parse_constant=non_finite, parse_float=finite)
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from None
    except IsADirectoryError:
        raise ValueError(f"{path}: is a directory, not a JSON file") from None


def read_converted_config(config_path: str) -> dict:
    """``model_config.json`` of a converted checkpoint: an object with ``kind`` and ``config``, numbers finite;
    else one ``ValueError`` naming the file."""
    meta = read_finite_json(config_path)
    if not isinstance(meta, dict) or not isinstance(meta.get("config"), dict) or "kind" not in meta:
        raise ValueError(f"{config_path}: expected an object with 'kind' and 'config' (written by import-hf)")
    return meta


def load_converted(out_dir: str | os.PathLike, abstract_state: Any | None = None) -> tuple[str, dict, Any]:
    """``(kind, config dict, params)`` from ``save_converted``'s directory.

    With ``abstract_state`` (e.g. from ``nnx.get_abstract_model``) params come back as an nnx State
    with its shardings; without it, as the pure dict of arrays orbax stored.
    """
    import jax
    import orbax.checkpoint as ocp
    from flax import nnx

    out_dir = os.path.abspath(os.fspath(out_dir))
    config_path = os.path.join(out_dir, CONFIG_FILE)
    if not os.path.exists(config_path):
        raise FileNotFoundError(f"{config_path} not found (not a converted checkpoint)")
    meta = read_converted_config(config_path)
    checkpointer = ocp.StandardCheckpointer()
    params_dir = os.path.join(out_dir, PARAMS_DIR)
    if not os.path.isdir(params_dir):
        raise ConvertedCheckpointError(f"{params_dir}: missing (the converted params; written by import-hf)")
    try:
        if abstract_state is None:
            return meta["kind"], meta["config"], checkpointer.restore(params_dir)
        restored = checkpointer.restore(params_dir, nnx.to_pure_dict(abstract_state))
    except Exception as err:  # noqa: BLE001 - orbax/tensorstore errors (a bare JSONDecodeError among them)
        drop_closed_loop_callbacks()
        raise ConvertedCheckpointError(f"{params_dir}: cannot restore the params ({restore_error_text(err)})") from None
    state = jax.tree.map(lambda x: x, abstract_state)  # a fresh State, so the caller's target stays abstract
    nnx.replace_by_pure_dict(state, restored)
    return meta["kind"], meta["config"], state


def restore_error_text(err: BaseException) -> str:
    """An orbax/tensorstore restore error in one short line: its type and first line, without the tensorstore
    spec JSON it appends (``[tensorstore_spec=...]``); the message names the damaged file where tensorstore does."""
    import re

    lines = str(err).split(" [tensorstore_spec=")[0].splitlines()
    first = lines[0].strip() if lines else ""
    if not first:
        return type(err).__name__
    text = first[:300] + ("..." if len(first) > 300 else "")
    files = re.findall(r'local file "([^"]+)"', first)  # the innermost file tensorstore names is the damaged one
    if files and files[-1] not in text:
        text += f" (file {files[-1]})"
    return f"{type(err).__name__}: {text}"


def drop_closed_loop_callbacks() -> None:
    """After a failed orbax restore, tensorstore reads still in flight finish on its own threads and call into the
    asyncio loop that orbax has already closed: each prints a ``RuntimeError: Event loop is closed`` traceback
    (an unraisable exception) after the one error line, at random. From then on those, and only those, are dropped
    (``sys.unraisablehook``); every other unraisable exception still reaches the hook that was there."""
    import sys

    previous = sys.unraisablehook
    if getattr(previous, "drops_closed_loop", False):
        return

    def hook(unraisable):
        value = unraisable.exc_value
        if unraisable.object is None and isinstance(value, RuntimeError) and str(value) == "Event loop is closed":
            return
        previous(unraisable)

    hook.drops_closed_loop = True
    sys.unraisablehook = hook
