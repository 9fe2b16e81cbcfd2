"""The tfds layout of an RLDS dataset on disk, ``DATA_DIR/NAME/VERSION/{dataset_info.json, features.json, shards}``.

A leaf of the data room: the readers (``data.sources``) and the declarations (``data.declared``, which checks a
declaration against ``features.json``) both need where a dataset's version lives and what a step feature is, and
neither may import the other for it.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from motionvla_jax.data.errors import DatasetNotFoundError
from motionvla_jax.data.spec import DatasetSpec

def dataset_dir(spec: DatasetSpec, data_dir: str | os.PathLike, version: str | None = None) -> Path:
    """``DATA_DIR/NAME/VERSION`` of dataset ``spec``, checking that it holds a prepared tfds dataset.

    Without ``version`` the spec's release versions are tried newest first.
    """
    name = spec.name
    root = Path(data_dir) / name
    if version is not None:
        check_version(version)
    candidates = (version,) if version else spec.versions
    for candidate in candidates:
        path = root / candidate
        if (path / "dataset_info.json").is_file():
            return path
    found = sorted(p.name for p in root.iterdir() if p.is_dir()) if root.is_dir() else []
    raise DatasetNotFoundError(
        f"dataset {name!r}: no dataset_info.json under {root}/{{{','.join(candidates)}}} "
        f"(found versions: {found or 'none'}); expected the tfds layout DATA_DIR/NAME/VERSION/")


VERSION_PATTERN = re.compile(r"[0-9]+\.[0-9]+\.[0-9]+")


def check_version(version: str) -> str:
    """A tfds version ``MAJOR.MINOR.PATCH``; anything else (``../..``, ``1.0.0/x``) is refused before it is joined
    to a path, so a version can never point outside ``DATA_DIR/NAME``."""
    if not isinstance(version, str) or not VERSION_PATTERN.fullmatch(version):
        raise ValueError(f"--version {version!r}: a dataset version is MAJOR.MINOR.PATCH (like 0.1.0), "
                         "not a path")
    return version


def rlds_feature(features, key: str) -> tuple[str, tuple[int, ...]] | None:
    """``(kind, shape)`` of step feature ``key`` ("observation/wrist_image") of a tfds ``FeaturesDict``, kind in
    image / text / number / other; None when the dataset has no such feature."""
    import tensorflow_datasets as tfds

    node = features["steps"]
    node = getattr(node, "feature", node)
    for part in key.split("/"):
        if not isinstance(node, tfds.features.FeaturesDict) or part not in node.keys():
            return None
        node = node[part]
    if isinstance(node, tfds.features.Image):
        return "image", tuple(node.shape)
    if isinstance(node, tfds.features.Text):
        return "text", ()
    if isinstance(node, tfds.features.Tensor):
        dtype = np.dtype(node.np_dtype)
        if np.issubdtype(dtype, np.number):
            return "number", tuple(node.shape)
        return str(dtype), tuple(node.shape)
    return type(node).__name__, ()
