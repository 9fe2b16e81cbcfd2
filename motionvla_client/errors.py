"""Errors the evaluation clients raise for bad input or a bad peer: one line naming what was wrong.

They subclass ``ValueError`` so ``motionvla eval`` prints them as one line (``motionvla_jax/cli.py``), like every
other input error of the project.
"""

from __future__ import annotations


class EvalError(ValueError):
    """A bad argument, a bad results file, or a server / policy that does not fit the benchmark."""


class ServerError(EvalError):
    """The policy server could not be reached, or answered something that is not a valid action."""
