"""Build device meshes with explicit axis types.

``jax.make_mesh`` defaults to Explicit axes on jax 0.10, which breaks GSPMD-style code that relies on
``with_sharding_constraint`` and logical rules (contracting dims sharded -> ShardingTypeError). Every mesh
of the project is built here, so the axis types are always stated.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import jax
from jax.sharding import AxisType, Mesh


class MeshConfigError(ValueError):
    """A mesh shape or axis list that cannot be built on the available devices."""


def make_mesh(
    shape: Sequence[int],
    names: Sequence[str],
    devices: Sequence[jax.Device] | None = None,
    *,
    axis_type: AxisType = AxisType.Auto,
) -> Mesh:
    """A mesh of ``shape`` over ``devices`` (default: all), every axis of ``axis_type`` (default Auto).

    One entry of ``shape`` may be -1: it takes whatever the other axes leave of the device count.
    """
    shape = [int(s) for s in shape]
    names = tuple(str(n) for n in names)
    if len(shape) != len(names):
        raise MeshConfigError(f"mesh shape {shape} and axis names {names} differ in length")
    if len(set(names)) != len(names):
        raise MeshConfigError(f"mesh axis names {names} repeat a name")
    devices = list(jax.devices() if devices is None else devices)
    if shape.count(-1) > 1:
        raise MeshConfigError(f"mesh shape {shape} has more than one -1")
    if -1 in shape:
        known = math.prod(s for s in shape if s != -1)
        if known <= 0 or len(devices) % known:
            raise MeshConfigError(f"mesh shape {shape} does not divide {len(devices)} devices")
        shape[shape.index(-1)] = len(devices) // known
    if any(s <= 0 for s in shape):
        raise MeshConfigError(f"mesh shape {shape} has a non-positive axis")
    if math.prod(shape) != len(devices):
        raise MeshConfigError(f"mesh shape {shape} needs {math.prod(shape)} devices, got {len(devices)}")
    return jax.make_mesh(tuple(shape), names, axis_types=(axis_type,) * len(names), devices=devices)
