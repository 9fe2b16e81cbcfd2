"""`motionvla demo --out OUT`: the quick Meta-World experiment (see ``experiment/cli.py``)."""

from __future__ import annotations

from motionvla_jax.experiment.cli import register_demo as register  # noqa: F401
