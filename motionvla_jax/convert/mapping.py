"""Generic name/shape mapping between a Hugging Face tensor dict and an NNX state.

A table of ``Rule``s says which HF tensor fills which of our parameters and how its layout changes.
Templates name layer indices with ``{i}`` (any ``{name}`` works), e.g.
``Rule("model.layers.{i}.mlp.up_proj.weight", "layers.{i}.mlp.up_proj.kernel", TRANSPOSE)``.
Import checks the result against the model's abstract state: every HF tensor is used exactly once
(or explicitly ignored), every parameter is filled exactly once, and shapes and dtypes agree. All
problems are collected and raised together in one ``MappingError`` so a bad table is fixed in one go.
The same table drives export in the reverse direction.

Stacked layers: our models hold repeated layers as one module whose parameters have a leading
``layers`` dimension (``models.stack``), e.g. ``layers.attn.q_proj.kernel [n, in, out]``. Rule tables
still name one layer (``layers.{i}.attn.q_proj.kernel``): ``layer_params`` splits stacked arrays (or
shapes) into those per-layer names before matching, and ``stacked_params`` joins them again, so every
missing, unexpected or mis-shaped tensor is still reported by its layer.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import numpy as np

Array = np.ndarray


class MappingError(ValueError):
    """Missing, unexpected, doubly used or mis-shaped tensors between a checkpoint and a model."""


@dataclasses.dataclass(frozen=True)
class Transform:
    """Layout change HF -> ours (``to_ours(array, our_shape)``) and back (``to_hf(array)``)."""

    name: str
    to_ours: Callable[[Array, tuple[int, ...]], Array]
    to_hf: Callable[[Array], Array]


IDENTITY = Transform("identity", lambda a, shape: a, lambda a: a)
# torch Linear weight [out, in] <-> our kernel [in, out]
TRANSPOSE = Transform("transpose", lambda a, shape: a.T, lambda a: a.T)
# torch Conv2d weight [out, in, kh, kw] <-> our [kh, kw, in, out]
CONV2D = Transform("conv2d", lambda a, shape: a.transpose(2, 3, 1, 0), lambda a: a.transpose(3, 2, 0, 1))


def reshape_to(hf_shape: Callable[[tuple[int, ...]], tuple[int, ...]] | None = None) -> Transform:
    """Reshape to our shape on import; on export to ``hf_shape(our_shape)`` (export unsupported without it)."""

    def back(a: Array) -> Array:
        if hf_shape is None:
            raise MappingError("this reshape rule has no HF shape for export")
        return a.reshape(hf_shape(a.shape))

    return Transform("reshape", lambda a, shape: a.reshape(shape), back)


def _template_regex(template: str) -> re.Pattern:
    parts = re.split(r"\{(\w+)\}", template)
    out = []
    for i, part in enumerate(parts):
        out.append(f"(?P<{part}>\\d+)" if i % 2 else re.escape(part))
    return re.compile("^" + "".join(out) + "$")


@dataclasses.dataclass(frozen=True)
class Rule:
    hf: str
    ours: str
    transform: Transform = IDENTITY

    def __post_init__(self):
        if set(re.findall(r"\{(\w+)\}", self.hf)) != set(re.findall(r"\{(\w+)\}", self.ours)):
            raise ValueError(f"rule {self.hf!r} -> {self.ours!r}: the two templates name different placeholders")

    def match_hf(self, name: str) -> str | None:
        m = _template_regex(self.hf).match(name)
        return None if m is None else self.ours.format(**m.groupdict())

    def match_ours(self, name: str) -> str | None:
        m = _template_regex(self.ours).match(name)
        return None if m is None else self.hf.format(**m.groupdict())


def path_to_name(path: Sequence[Any]) -> str:
    """NNX state path ``('layers', 0, 'attn', 'q_proj', 'kernel')`` -> ``'layers.0.attn.q_proj.kernel'``."""
    return ".".join(str(p) for p in path)


def flat_params(state: Any) -> dict[str, Any]:
    """Dotted name -> leaf value (array or ShapeDtypeStruct) of an nnx State."""
    from flax import nnx

    return {path_to_name(path): var.get_value() for path, var in nnx.to_flat_state(state)}


def _stack_parts(name: str, stacks: Sequence[str]) -> tuple[str, str] | None:
    """``("layers", "attn.q_proj.kernel")`` for a name under one of the stack roots ``stacks``."""
    for root in stacks:
        if name.startswith(root + "."):
            return root, name[len(root) + 1 :]
    return None


def layer_params(flat: Mapping[str, Any], stacks: Sequence[str]) -> dict[str, Any]:
    """``flat`` (dotted name -> array or ShapeDtypeStruct) with each parameter under a stack root in
    ``stacks`` split along its leading dimension into ``root.{i}.rest`` entries."""
    from jax import ShapeDtypeStruct

    out: dict[str, Any] = {}
    for name, value in flat.items():
        parts = _stack_parts(name, stacks)
        if parts is None:
            out[name] = value
            continue
        root, rest = parts
        for i in range(value.shape[0]):
            if isinstance(value, ShapeDtypeStruct):
                out[f"{root}.{i}.{rest}"] = ShapeDtypeStruct(tuple(value.shape[1:]), value.dtype)
            else:
                out[f"{root}.{i}.{rest}"] = value[i]
    return out


def stacked_params(per_layer: Mapping[str, Array], like: Mapping[str, Any], stacks: Sequence[str]) -> dict[str, Array]:
    """The inverse of ``layer_params``: ``root.{i}.rest`` arrays joined into the names (and layer counts) of ``like``."""
    out: dict[str, Array] = {}
    for name, target in like.items():
        parts = _stack_parts(name, stacks)
        if parts is None:
            out[name] = per_layer[name]
        else:
            root, rest = parts
            out[name] = np.stack([np.asarray(per_layer[f"{root}.{i}.{rest}"]) for i in range(target.shape[0])])
    return out


def fill_state(abstract_state: Any, values: Mapping[str, Array]) -> Any:
    """A concrete nnx State shaped like ``abstract_state`` holding ``values`` (keyed by dotted name)."""
    from flax import nnx

    leaves = []
    for path, var in nnx.to_flat_state(abstract_state):
        leaves.append((path, var.replace(values[path_to_name(path)])))
    return nnx.from_flat_state(leaves)


class NonFiniteTensorError(MappingError):
    """A weight holding NaN or inf: refused on import and export, naming the tensor and its file."""


def check_finite(array: Array, what: str, where: str, *, cast: str | None = None) -> None:
    """Raises ``NonFiniteTensorError`` when a floating ``array`` holds NaN or inf (``cast``: the dtype it was just
    cast to, where a finite value beyond that dtype's range became inf). One pass over the values."""
    finite = np.isfinite(array)
    if finite.all():
        return
    bad = int(finite.size - np.count_nonzero(finite))
    first = tuple(int(i) for i in np.unravel_index(int(np.argmin(finite.reshape(-1))), array.shape))
    after = f" after the cast to {cast} (finite values beyond its range)" if cast else ""
    raise NonFiniteTensorError(f"{where}: {what} holds {bad} NaN/inf value(s) of {finite.size}{after}, first at "
                               f"index {first}; the weights are damaged")


def _file_of(reader: Any, name: str, source: str) -> str:
    """The file holding tensor ``name`` where the reader knows it (safetensors shards), else ``source``."""
    import os

    try:
        return os.path.join(source, reader.file_of(name))
    except (AttributeError, KeyError, TypeError):
        return source


def _first_match(rules: Sequence[Rule], name: str, hf_side: bool) -> tuple[Rule, str] | None:
    for rule in rules:
        other = rule.match_hf(name) if hf_side else rule.match_ours(name)
        if other is not None:
            return rule, other
    return None


def _is_float(dtype: Any) -> bool:
    return np.issubdtype(np.dtype(dtype), np.floating) or str(dtype) in ("bfloat16", "float16")


def import_tensors(
    reader: Any,
    rules: Sequence[Rule],
    targets: Mapping[str, Any],
    *,
    source: str,
    ignore: Iterable[str] = (),
) -> dict[str, Array]:
    """HF tensors from ``reader`` (``keys()``/``get(name)``) mapped onto ``targets`` (name -> shape/dtype).

    ``ignore`` holds regexes of HF names that are allowed to stay unused (e.g. a tied ``lm_head.weight``).
    Floating tensors are cast to the target dtype; any other dtype difference is an error.
    """
    ignore_re = [re.compile(p) for p in ignore]
    errors: list[str] = []
    out: dict[str, Array] = {}
    source_of: dict[str, str] = {}  # every parameter some tensor was mapped to, good or bad
    for hf_name in reader.keys():
        found = _first_match(rules, hf_name, hf_side=True)
        if found is None:
            if not any(p.fullmatch(hf_name) for p in ignore_re):
                errors.append(f"unexpected tensor {hf_name!r} (no rule maps it)")
            continue
        rule, ours = found
        if ours not in targets:
            errors.append(f"tensor {hf_name!r} maps to {ours!r}, which the model does not have")
            continue
        if ours in source_of:
            errors.append(f"parameter {ours!r} is filled twice: by {source_of[ours]!r} and {hf_name!r}")
            continue
        source_of[ours] = hf_name
        target = targets[ours]
        raw = np.asarray(reader.get(hf_name))
        if _is_float(raw.dtype):  # a NaN/inf weight would import fine and train or serve garbage
            check_finite(raw, f"tensor {hf_name!r}", _file_of(reader, hf_name, source))
        array = np.asarray(rule.transform.to_ours(raw, tuple(target.shape)))
        if tuple(array.shape) != tuple(target.shape):
            errors.append(
                f"tensor {hf_name!r} -> {ours!r}: shape {tuple(array.shape)} after {rule.transform.name}, "
                f"model expects {tuple(target.shape)}"
            )
            continue
        if np.dtype(array.dtype) != np.dtype(target.dtype):
            if not (_is_float(array.dtype) and _is_float(target.dtype)):
                errors.append(f"tensor {hf_name!r} -> {ours!r}: dtype {array.dtype}, model expects {target.dtype}")
                continue
            narrowing = np.dtype(target.dtype).itemsize < np.dtype(array.dtype).itemsize
            with np.errstate(over="ignore"):  # an overflow is refused just below, naming the tensor
                array = array.astype(target.dtype)
            if narrowing:  # float32 -> bfloat16/float16: a finite value beyond the range becomes inf
                check_finite(array, f"tensor {hf_name!r}", _file_of(reader, hf_name, source),
                             cast=str(target.dtype))
        out[ours] = array
    missing = sorted(set(targets) - set(source_of))
    errors.extend(f"missing tensor for parameter {name!r}" for name in missing)
    if errors:
        shown = "\n  ".join(errors[:30]) + (f"\n  ... and {len(errors) - 30} more" if len(errors) > 30 else "")
        raise MappingError(f"{source}: {len(errors)} mapping problem(s):\n  {shown}")
    return out


def export_tensors(values: Mapping[str, Array], rules: Sequence[Rule], *, source: str = "model") -> dict[str, Array]:
    """Our dotted-name arrays -> HF name -> array through the same rules; every parameter must map."""
    errors: list[str] = []
    out: dict[str, Array] = {}
    for ours, array in values.items():
        found = _first_match(rules, ours, hf_side=False)
        if found is None:
            errors.append(f"parameter {ours!r} has no rule")
            continue
        rule, hf_name = found
        if hf_name in out:
            errors.append(f"HF tensor {hf_name!r} is produced twice")
            continue
        array = np.asarray(array)
        if _is_float(array.dtype):
            check_finite(array, f"parameter {ours!r}", source)
        out[hf_name] = np.ascontiguousarray(rule.transform.to_hf(array))
    if errors:
        raise MappingError(f"{source}: {len(errors)} export problem(s):\n  " + "\n  ".join(errors[:30]))
    return out
