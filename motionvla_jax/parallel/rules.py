"""Logical axis names -> mesh axes.

Parameters and activations name their dimensions with logical names (``embed``, ``mlp``, ``heads`` ...);
a rules table says which mesh axis, if any, shards each name. The table is data passed in by the
caller, never module state. Resolution is forgiving in three ways so that one table serves every mesh:
- mesh axes that the mesh does not have are dropped (the default table names ``data``, ``fsdp`` and
  ``model``; a ``(data, model)`` mesh simply has no FSDP);
- a mesh axis already used by an earlier dimension of the same array is not used again;
- when the array shape is known, mesh axes are kept only while their product divides the dimension
  (2 KV heads on a 4-way model axis stay replicated).
The last two fall back to replication where the table asked for sharding; ``fallbacks`` says where and why, so
that a 256-way FSDP run that keeps whole weights on every device says so at startup (``replication_report``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import jax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

MeshAxes = str | tuple[str, ...] | None
Rules = tuple[tuple[str, MeshAxes], ...]

# Data parallel over ("data", "fsdp"), weights FSDP-sharded on their embed dim, tensor parallel on "model".
DEFAULT_RULES: Rules = (
    ("batch", ("data", "fsdp")),
    ("length", None),
    ("embed", "fsdp"),
    ("mlp", "model"),
    ("heads", "model"),
    ("kv_heads", "model"),
    ("head_dim", None),
    ("vocab", "model"),
    ("layers", None),
    ("norm", None),
    ("kv_length", None),
    ("lora_rank", None),  # LoRA adapters (models.lora): A [.., embed, rank], B [.., rank, out]; the rank is tiny
)


class UnknownLogicalAxisError(ValueError):
    """A logical axis name that the rules table does not define."""


def extend_rules(base: Rules, extra: Sequence[tuple[str, MeshAxes]]) -> Rules:
    """``base`` with ``extra`` entries added; an extra entry replaces a base entry of the same name."""
    extra_names = {name for name, _ in extra}
    return tuple((n, a) for n, a in base if n not in extra_names) + tuple((n, a) for n, a in extra)


def _rules_dict(rules: Rules) -> dict[str, MeshAxes]:
    table: dict[str, MeshAxes] = {}
    for name, axes in rules:
        table.setdefault(name, axes)  # first entry wins, like flax's rule lists
    return table


def _as_tuple(axes: MeshAxes) -> tuple[str, ...]:
    if axes is None:
        return ()
    return (axes,) if isinstance(axes, str) else tuple(axes)


@dataclasses.dataclass(frozen=True)
class Fallback:
    """A mesh axis (of size > 1) that the rules asked to shard a dimension on and resolution dropped."""
    dim: int
    logical: str
    axis: str
    why: str


def logical_to_spec(
    logical_axes: Sequence[str | None],
    rules: Rules = DEFAULT_RULES,
    *,
    mesh_axis_sizes: Mapping[str, int] | None = None,
    shape: Sequence[int] | None = None,
) -> PartitionSpec:
    """The PartitionSpec for an array whose dims carry ``logical_axes``.

    ``mesh_axis_sizes`` (axis name -> size) enables dropping absent axes and, with ``shape``, the
    divisibility check; without it only the once-per-array rule applies.
    """
    return _resolve(logical_axes, rules, mesh_axis_sizes, shape)[0]


def fallbacks(logical_axes: Sequence[str | None], rules: Rules = DEFAULT_RULES, *,
              mesh_axis_sizes: Mapping[str, int], shape: Sequence[int]) -> list[Fallback]:
    """The mesh axes ``logical_to_spec`` dropped for this array although the mesh has them (size > 1): a
    dimension the axes do not divide, or an axis an earlier dimension already took."""
    return _resolve(logical_axes, rules, mesh_axis_sizes, shape)[1]


def _resolve(logical_axes, rules, mesh_axis_sizes, shape) -> tuple[PartitionSpec, list[Fallback]]:
    dropped: list[Fallback] = []
    table = _rules_dict(rules)
    if shape is not None and len(shape) != len(logical_axes):
        raise ValueError(f"logical axes {tuple(logical_axes)} do not match an array of shape {tuple(shape)}")
    used: set[str] = set()
    out: list[MeshAxes] = []
    for dim, name in enumerate(logical_axes):
        if name is None:
            out.append(None)
            continue
        if name not in table:
            raise UnknownLogicalAxisError(
                f"logical axis {name!r} has no rule; known names: {sorted(table)} (add it with extend_rules)"
            )
        kept: list[str] = []
        wanted = _as_tuple(table[name])
        for k, axis in enumerate(wanted):
            if axis in used:
                if mesh_axis_sizes is not None and mesh_axis_sizes.get(axis, 1) > 1:
                    dropped.append(Fallback(dim, name, axis, f"mesh axis {axis!r} already shards an earlier "
                                                             f"dimension of this array"))
                continue
            if mesh_axis_sizes is not None:
                if axis not in mesh_axis_sizes:
                    continue
                if shape is not None:
                    size = math.prod(mesh_axis_sizes[a] for a in kept) * mesh_axis_sizes[axis]
                    if shape[dim] % size:
                        product = " x ".join(f"{a}={mesh_axis_sizes[a]}" for a in [*kept, axis])
                        for rest in wanted[k:]:
                            if mesh_axis_sizes.get(rest, 1) > 1 and rest not in used:
                                why = (f"{shape[dim]} is not divisible by {size} ({product})" if rest == axis else
                                       f"follows {axis!r}, which does not divide {shape[dim]}")
                                dropped.append(Fallback(dim, name, rest, why))
                        break
            kept.append(axis)
        used.update(kept)
        out.append(None if not kept else kept[0] if len(kept) == 1 else tuple(kept))
    while out and out[-1] is None:  # P('x', None) == P('x'); trailing Nones only add noise to reprs
        out.pop()
    return PartitionSpec(*out), dropped


def _axis_sizes(mesh: Any) -> dict[str, int]:
    return dict(zip(mesh.axis_names, mesh.axis_sizes, strict=True))


def _is_variable(x: Any) -> bool:
    from flax import nnx

    return isinstance(x, nnx.Variable)


def variable_logical_axes(var: Any) -> tuple[str | None, ...] | None:
    """The logical names a variable was created with (``out_sharding`` metadata), or None."""
    meta = var.get_metadata()
    names = meta.get("out_sharding") or meta.get("sharding_names") or meta.get("sharding")
    return tuple(names) if names else None


def state_partition_specs(state: Any, mesh: Mesh | None = None, rules: Rules = DEFAULT_RULES) -> Any:
    """A tree like ``state`` (an nnx State, concrete or abstract) with a PartitionSpec per variable.

    Variables without logical names are replicated. With ``mesh`` the forgiving resolution applies.
    """
    sizes = None if mesh is None else _axis_sizes(mesh)

    def spec_of(var: Any) -> Any:
        names = variable_logical_axes(var)
        shape = tuple(var.get_value().shape)
        if names is None:
            return var.replace(PartitionSpec())
        try:
            return var.replace(logical_to_spec(names, rules, mesh_axis_sizes=sizes, shape=shape))
        except ValueError as err:
            raise type(err)(f"variable with logical axes {names} and shape {shape}: {err}") from None

    return jax.tree.map(spec_of, state, is_leaf=_is_variable)


@dataclasses.dataclass(frozen=True)
class Replicated:
    """One parameter kept whole along a dimension where the rules asked for sharding."""
    name: str
    shape: tuple[int, ...]
    dim: int
    logical: str
    axis: str
    why: str

    def line(self) -> str:
        return (f"{self.name} {list(self.shape)}: dim {self.dim} ({self.logical}) replicated instead of sharded "
                f"on {self.axis!r}: {self.why}")


def replication_report(state: Any, mesh: Mesh, rules: Rules = DEFAULT_RULES) -> list[Replicated]:
    """Every variable of ``state`` (an nnx State, abstract or concrete) with a dimension that falls back to
    replication on ``mesh``, named by its path; each (variable, dimension, axis) once."""
    sizes = _axis_sizes(mesh)
    leaves = jax.tree_util.tree_flatten_with_path(state, is_leaf=_is_variable)[0]
    out = []
    for path, var in leaves:
        names = variable_logical_axes(var) if _is_variable(var) else None
        if names is None:
            continue
        shape = tuple(var.get_value().shape)
        name = "/".join(str(getattr(k, "key", getattr(k, "idx", getattr(k, "name", k)))) for k in path)
        out += [Replicated(name, shape, f.dim, f.logical, f.axis, f.why)
                for f in fallbacks(names, rules, mesh_axis_sizes=sizes, shape=shape)]
    return out


def state_shardings(state: Any, mesh: Mesh, rules: Rules = DEFAULT_RULES) -> Any:
    """NamedShardings for every variable of ``state`` on ``mesh`` (for jit in/out_shardings, device_put)."""
    specs = state_partition_specs(state, mesh, rules)
    return jax.tree.map(lambda p: NamedSharding(mesh, p), specs, is_leaf=lambda x: isinstance(x, PartitionSpec))


def shard_state(state: Any, mesh: Mesh, rules: Rules = DEFAULT_RULES) -> Any:
    """``state`` placed on ``mesh`` according to its logical names."""
    return jax.device_put(state, state_shardings(state, mesh, rules))


def _context_rules() -> Rules | None:
    from flax.core import spmd

    rules = spmd.get_logical_axis_rules()
    return tuple(rules) if rules else None


def constrain(x: jax.Array, logical_axes: Sequence[str | None], rules: Rules | None = None) -> jax.Array:
    """Sharding constraint on an activation by logical names; a no-op when no mesh is set.

    The mesh comes from the caller's ``jax.set_mesh`` context; rules from ``rules``, else the caller's
    ``nnx.logical_axis_rules`` context, else ``DEFAULT_RULES``.
    """
    mesh = jax.sharding.get_abstract_mesh()
    if mesh.empty:
        return x
    rules = rules if rules is not None else (_context_rules() or DEFAULT_RULES)
    spec = logical_to_spec(logical_axes, rules, mesh_axis_sizes=_axis_sizes(mesh), shape=x.shape)
    return jax.lax.with_sharding_constraint(x, NamedSharding(mesh, spec))
