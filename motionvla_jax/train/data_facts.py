"""What each dataset's frames looked like, read from the data at training time and kept in the checkpoint's assets.

Why: a client outside the repository must reproduce the training observation (which camera, at what size before
the policy's crop and resize, through which JPEG quality), and only the training data know it. The facts are read
from the dataset itself, once per run: the registry's camera and state keys and rate, the first stored frame
(its size, its encoding and, for JPEG, the quality its quantization tables were written with) and, where the
dataset has one, the generator's own record (``generation.json`` of ``motionvla sim generate``: camera pose,
image size, rates) and its ``dataset_info.json`` description. ``policy.observation`` serves them in the metadata
frame. A dataset that cannot be read here gets an ``unreadable`` entry; the run itself reads it later and fails
there with its own error.
"""

from __future__ import annotations

import functools
import io
import json
from pathlib import Path
from typing import Any

import numpy as np

OBSERVATION = "observation"  # the assets key


@functools.lru_cache(maxsize=1)
def _quality_tables() -> dict[int, tuple[int, ...]]:
    """Luminance quantization table of libjpeg (PIL and TensorFlow alike) at every quality 1..100."""
    from PIL import Image

    out = {}
    blank = Image.new("RGB", (8, 8))
    for quality in range(1, 101):
        buffer = io.BytesIO()
        blank.save(buffer, format="JPEG", quality=quality)
        out[quality] = tuple(Image.open(io.BytesIO(buffer.getvalue())).quantization[0])
    return out


def jpeg_quality(data: bytes) -> int | None:
    """The libjpeg quality whose standard luminance table a JPEG was written with (None for custom tables)."""
    from PIL import Image

    table = tuple(Image.open(io.BytesIO(data)).quantization.get(0, ()))
    for quality, reference in _quality_tables().items():
        if reference == table:
            return quality
    return None


def image_facts(value) -> dict[str, Any]:
    """``render_size`` [H, W], ``encoding`` and (JPEG) ``jpeg_quality`` of one stored frame (bytes or an array)."""
    if isinstance(value, bytes):
        from PIL import Image

        image = Image.open(io.BytesIO(value))
        encoding = (image.format or "unknown").lower()
        return {"render_size": [image.height, image.width], "encoding": encoding,
                "jpeg_quality": jpeg_quality(value) if encoding == "jpeg" else None}
    array = np.asarray(value)
    return {"render_size": [int(array.shape[0]), int(array.shape[1])], "encoding": "raw", "jpeg_quality": None}


def dataset_facts(dataset, data_dir: str) -> dict[str, Any]:
    """The recorded facts of one dataset, its ``DatasetSpec`` or a name looked up here (see the module docstring)."""
    from motionvla_jax.data import sources
    from motionvla_jax.data.steps import StepTable

    spec = sources.resolve(dataset, data_dir)
    name = spec.name
    facts: dict[str, Any] = {"camera": spec.image_key, "wrist_camera": spec.wrist_image_key,
                             "state_key": spec.proprio_key, "control_hz": float(spec.fps), "notes": spec.notes}
    if spec.source_format != "rlds":
        facts["unreadable"] = f"{spec.source_format} storage: frames are decoded video, not read here"
        return facts
    try:
        path = sources.dataset_dir(spec, data_dir)
        raw = sources.EpisodeSource(path, "train")[0]
        steps = StepTable(raw, dataset=name, episode=0)
        facts.update(image_facts(steps.raw(0, spec.image_key)))
        if spec.wrist_image_key is not None:
            try:
                facts["wrist_render_size"] = image_facts(steps.raw(0, spec.wrist_image_key))["render_size"]
            except (KeyError, ValueError):
                facts["wrist_render_size"] = None
        if spec.proprio_key is not None:
            facts["state_dim"] = int(np.asarray(steps.raw(0, spec.proprio_key)).size)
    except (OSError, ValueError, KeyError, IndexError) as err:
        facts["unreadable"] = " ".join(str(err).split())[:300]
        return facts
    facts.update(_generator_record(Path(path)))
    return facts


def _generator_record(path: Path) -> dict[str, Any]:
    out: dict[str, Any] = {}
    try:
        info = json.loads((path / "dataset_info.json").read_text())
        if info.get("description"):
            out["description"] = str(info["description"])
    except (OSError, ValueError, AttributeError):
        pass
    try:
        generation = json.loads((path / "generation.json").read_text())
    except (OSError, ValueError):
        return out
    request = generation.get("request", {}) if isinstance(generation, dict) else {}
    out["generation"] = {key: value for key, value in {
        "camera": request.get("camera"), "image_size": request.get("image_size"), "seed": request.get("seed"),
        "control_hz": generation.get("control_hz"), "sim_hz": generation.get("sim_hz")}.items()
        if value is not None}
    return out


def record(config, specs: dict | None = None) -> dict[str, dict[str, Any]]:
    """``{dataset: facts}`` for every dataset of a ``TrainConfig``'s mixture; ``specs`` (name -> ``DatasetSpec``,
    the pipeline's resolved datasets) are used as they are, not looked up again."""
    specs = specs or {}
    return {name: dataset_facts(specs.get(name, name), config.data.data_dir) for name in config.data.datasets}
