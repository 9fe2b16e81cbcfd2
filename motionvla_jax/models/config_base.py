"""What every model config shares: precision and remat fields, validation, dict round trips, named presets."""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, Literal

import jax
import jax.numpy as jnp

DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16, "float16": jnp.float16}
RematPolicy = Literal["none", "full", "dots"]
REMAT_POLICIES = {
    "full": None,  # save nothing, recompute the whole layer
    "dots": jax.checkpoint_policies.dots_with_no_batch_dims_saveable,  # keep weight matmul outputs
}


class ConfigMixin:
    """``replace``, ``to_dict``/``from_dict`` (unknown keys are an error) and ``preset`` for frozen dataclasses.

    A subclass sets ``PRESET_KIND`` (for messages) and fills ``_presets`` once its presets are defined.
    """

    PRESET_KIND: ClassVar[str] = "config"
    _presets: ClassVar[dict[str, Any]] = {}

    def replace(self, **changes):
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict):
        unknown = set(data) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"{cls.__name__} got unknown fields {sorted(unknown)}")
        return cls(**cls._fields_from_json(dict(data)))

    @classmethod
    def _fields_from_json(cls, data: dict) -> dict:
        """Hook for fields JSON cannot keep as they were (tuples come back as lists)."""
        return data

    @classmethod
    def preset(cls, name: str, **overrides):
        if name not in cls._presets:
            raise ValueError(f"unknown {cls.PRESET_KIND} preset {name!r}; choose from {sorted(cls._presets)}")
        return dataclasses.replace(cls._presets[name], **overrides)


class PrecisionMixin(ConfigMixin):
    """Compute dtype, master-weight dtype, remat policy and layer scanning: the fields ``dtype``, ``param_dtype``,
    ``remat`` and ``scan_layers``, which change how a model runs but not its weights."""

    def check_precision(self) -> None:
        name = type(self).__name__
        for field in ("dtype", "param_dtype"):
            if getattr(self, field) not in DTYPES:
                raise ValueError(f"{name}.{field}={getattr(self, field)!r} is not one of {sorted(DTYPES)}")
        if not isinstance(self.scan_layers, bool):
            raise ValueError(f"{name}.scan_layers={self.scan_layers!r} must be True or False")
        if self.remat not in ("none", *REMAT_POLICIES):
            raise ValueError(f"{name}.remat={self.remat!r} is not one of ['none', *{sorted(REMAT_POLICIES)}]")

    @property
    def compute_dtype(self) -> jnp.dtype:
        return DTYPES[self.dtype]

    @property
    def weight_dtype(self) -> jnp.dtype:
        return DTYPES[self.param_dtype]
