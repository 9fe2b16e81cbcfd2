"""Read and write Hugging Face safetensors checkpoints: one file, or shards named by an index.

Reading is lazy: tensors are loaded one at a time from the file that holds them, so a multi-GB
checkpoint never has to fit in memory twice.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Mapping

import numpy as np

from motionvla_jax import atomic


SINGLE_FILE = "model.safetensors"
INDEX_FILE = "model.safetensors.index.json"


class CheckpointFormatError(ValueError):
    """A safetensors checkpoint whose files or index are inconsistent."""


class SafetensorsReader:
    """Tensor name -> numpy array over a checkpoint directory (``with`` closes the files)."""

    def __init__(self, hf_dir: str | os.PathLike):
        self.hf_dir = os.fspath(hf_dir)
        if not os.path.isdir(self.hf_dir):
            raise FileNotFoundError(f"checkpoint directory {self.hf_dir} does not exist")
        self._file_of: dict[str, str] = self._locate_tensors()
        self._handles: dict[str, object] = {}

    def _locate_tensors(self) -> dict[str, str]:
        index_path = os.path.join(self.hf_dir, INDEX_FILE)
        single_path = os.path.join(self.hf_dir, SINGLE_FILE)
        if os.path.exists(index_path):
            file_of = self._read_index(index_path)
            for name, file in sorted(file_of.items()):
                if not os.path.exists(os.path.join(self.hf_dir, file)):
                    raise FileNotFoundError(f"{index_path}: tensor {name!r} lives in {file}, which is missing")
            self._check_index_matches_files(index_path, file_of)
            return file_of
        if os.path.exists(single_path):
            with _open(single_path) as fh:
                return {name: SINGLE_FILE for name in fh.keys()}
        raise FileNotFoundError(f"{self.hf_dir}: neither {SINGLE_FILE} nor {INDEX_FILE} found")

    def _read_index(self, index_path: str) -> dict[str, str]:
        """The index's ``weight_map`` {tensor: shard file}, each shard a plain file name inside ``hf_dir``."""
        index = atomic.read_json(index_path, expect=None, error=CheckpointFormatError)
        weight_map = index.get("weight_map") if isinstance(index, dict) else None
        if not isinstance(weight_map, dict):
            raise CheckpointFormatError(f"{index_path}: 'weight_map' must be an object {{tensor name: shard file}}, "
                                        f"got {type(weight_map).__name__}")
        root = os.path.realpath(self.hf_dir)
        for name, file in weight_map.items():
            if not isinstance(file, str) or not file:
                raise CheckpointFormatError(f"{index_path}: tensor {name!r}: shard must be a file name, got {file!r}")
            # A shard outside the checkpoint directory (../x, /abs/x, or a symlink out) is refused, never read.
            target = os.path.realpath(os.path.join(root, file))
            if os.path.isabs(file) or os.path.commonpath([root, target]) != root:
                raise CheckpointFormatError(f"{index_path}: tensor {name!r}: shard {file!r} lies outside the "
                                            f"checkpoint directory {self.hf_dir}")
        return dict(weight_map)

    def _check_index_matches_files(self, index_path: str, file_of: dict[str, str]) -> None:
        for file in sorted(set(file_of.values())):
            with _open(os.path.join(self.hf_dir, file)) as fh:
                present = set(fh.keys())
            listed = {n for n, f in file_of.items() if f == file}
            if listed - present:
                raise CheckpointFormatError(
                    f"{index_path}: tensors {sorted(listed - present)[:5]} are listed in {file} but absent from it"
                )

    def _handle(self, file: str):
        if file not in self._handles:
            self._handles[file] = _open(os.path.join(self.hf_dir, file)).__enter__()
        return self._handles[file]

    def keys(self) -> list[str]:
        return sorted(self._file_of)

    def __contains__(self, name: str) -> bool:
        return name in self._file_of

    def __iter__(self) -> Iterator[str]:
        return iter(self.keys())

    def __len__(self) -> int:
        return len(self._file_of)

    def file_of(self, name: str) -> str:
        return self._file_of[name]

    def shape(self, name: str) -> tuple[int, ...]:
        return tuple(self._handle(self._file_of[name]).get_slice(name).get_shape())

    def get(self, name: str) -> np.ndarray:
        if name not in self._file_of:
            raise KeyError(f"{self.hf_dir}: no tensor named {name!r}")
        file = self._file_of[name]
        try:
            return self._handle(file).get_tensor(name)
        except Exception as err:  # noqa: BLE001 - SafetensorError has no importable base; name the file
            if type(err).__name__ != "SafetensorError":
                raise
            raise CheckpointFormatError(f"{os.path.join(self.hf_dir, file)}: cannot read tensor {name!r} "
                                        f"({err})") from None

    def close(self) -> None:
        for handle in self._handles.values():
            handle.__exit__(None, None, None)
        self._handles.clear()

    def __enter__(self) -> SafetensorsReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _open(path: str):
    """``safe_open`` of one file; a damaged file (bad or huge header, truncated body) is a
    ``CheckpointFormatError`` naming it instead of the library's own exception."""
    from safetensors import safe_open

    try:
        return safe_open(path, framework="numpy")
    except Exception as err:  # noqa: BLE001 - SafetensorError (a Rust exception type) and OSError
        if isinstance(err, OSError) or type(err).__name__ == "SafetensorError":
            raise CheckpointFormatError(f"{path}: not a readable safetensors file ({err})") from None
        raise


def write_safetensors(
    tensors: Mapping[str, np.ndarray],
    out_dir: str | os.PathLike,
    *,
    max_shard_bytes: int | None = None,
    metadata: Mapping[str, str] | None = None,
) -> list[str]:
    """Write ``tensors`` as ``model.safetensors``, or as shards plus an index when over ``max_shard_bytes``.

    Returns the written file names. ``metadata`` defaults to ``{"format": "pt"}``, which transformers expects.
    """
    from safetensors.numpy import save_file

    if max_shard_bytes is not None and not max_shard_bytes > 0:  # 0 or -1 would write one file per tensor
        raise ValueError(f"write_safetensors: max_shard_bytes must be > 0 or None, got {max_shard_bytes}")
    out_dir = os.fspath(atomic.ensure_dir(out_dir))
    # Readers prefer an index over model.safetensors: a leftover checkpoint here would be read instead of this one.
    stale = sorted(f for f in os.listdir(out_dir) if f.endswith((".safetensors", ".safetensors.index.json")))
    if stale:
        raise FileExistsError(f"{out_dir} already holds a checkpoint ({', '.join(stale[:3])}"
                              f"{', ...' if len(stale) > 3 else ''}); write into an empty directory")
    metadata = dict(metadata or {"format": "pt"})
    names = list(tensors)
    shards: list[list[str]] = [[]]
    size = 0
    for name in names:
        nbytes = int(np.asarray(tensors[name]).nbytes)
        if max_shard_bytes is not None and shards[-1] and size + nbytes > max_shard_bytes:
            shards.append([])
            size = 0
        shards[-1].append(name)
        size += nbytes
    contiguous = {n: np.ascontiguousarray(tensors[n]) for n in names}
    # Every file is written atomically and the index last: a kill never leaves a file a reader would trust.
    if len(shards) == 1:
        with atomic.atomic_path(os.path.join(out_dir, SINGLE_FILE), ".safetensors") as tmp:
            save_file(contiguous, str(tmp), metadata=metadata)
        return [SINGLE_FILE]
    files, weight_map = [], {}
    for i, shard in enumerate(shards):
        file = f"model-{i + 1:05d}-of-{len(shards):05d}.safetensors"
        with atomic.atomic_path(os.path.join(out_dir, file), ".safetensors") as tmp:
            save_file({n: contiguous[n] for n in shard}, str(tmp), metadata=metadata)
        files.append(file)
        weight_map.update({n: file for n in shard})
    total = int(sum(a.nbytes for a in contiguous.values()))
    atomic.write_text(os.path.join(out_dir, INDEX_FILE),
                      json.dumps({"metadata": {"total_size": total}, "weight_map": weight_map}, indent=2))
    return files + [INDEX_FILE]
