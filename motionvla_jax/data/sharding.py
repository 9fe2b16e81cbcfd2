"""Multi-host input: each JAX process reads its own shard, and host-local batches become global arrays on a mesh."""

from __future__ import annotations

import math
from collections.abc import Sequence

import grain
import jax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from motionvla_jax.batch import Batch

# Mesh axes that split the batch dimension, in this order, where the mesh has them (same as parallel.rules' "batch").
DEFAULT_BATCH_AXES = ("data", "fsdp")


def process_shard(
    dataset: grain.MapDataset, process_index: int | None = None, process_count: int | None = None
) -> grain.MapDataset:
    """Records ``process_index, process_index + process_count, ...`` of ``dataset``: disjoint per process, covering.

    Defaults come from jax; tests pass explicit values to build several "processes" in one interpreter.
    """
    process_index = jax.process_index() if process_index is None else int(process_index)
    process_count = jax.process_count() if process_count is None else int(process_count)
    if process_count < 1 or not 0 <= process_index < process_count:
        raise ValueError(f"process_index must be in [0, {process_count}), got {process_index}")
    return dataset[process_index::process_count]


def batch_spec(mesh: Mesh, batch_axes: Sequence[str] = DEFAULT_BATCH_AXES) -> PartitionSpec:
    """PartitionSpec of the leading (batch) dimension: the named axes the mesh has, others dropped."""
    present = tuple(axis for axis in batch_axes if axis in mesh.axis_names)
    if not present:
        raise ValueError(f"mesh axes {mesh.axis_names} contain none of the batch axes {tuple(batch_axes)}")
    return PartitionSpec(present if len(present) > 1 else present[0])


def to_global(batch: Batch, mesh: Mesh, batch_axes: Sequence[str] = DEFAULT_BATCH_AXES) -> Batch:
    """A host-local ``Batch`` (this process's rows) -> a ``Batch`` of global ``jax.Array``s sharded on the batch axes.

    The global batch is ``process_count`` times the local one; every process must call this with its own rows.
    """
    spec = batch_spec(mesh, batch_axes)
    sharding = NamedSharding(mesh, spec)
    axes = (spec[0],) if isinstance(spec[0], str) else spec[0]
    shards = math.prod(mesh.shape[axis] for axis in axes)
    global_size = batch.batch_size * jax.process_count()
    if global_size % shards:
        raise ValueError(
            f"global batch size {global_size} ({batch.batch_size} per process) is not divisible by the {shards} "
            f"batch shards of mesh {dict(mesh.shape)}"
        )
    return jax.tree.map(lambda leaf: jax.make_array_from_process_local_data(sharding, leaf), batch)

