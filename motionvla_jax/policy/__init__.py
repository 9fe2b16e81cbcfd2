"""Policy room: a checkpoint as a callable policy (constrained decoding, motion override) and its openpi server.

Imports nothing at package import time beyond the policy module itself; ``server`` is imported on use.
"""

from motionvla_jax.policy.policy import BatchResult, Policy, PolicyInputError, PolicyResult

__all__ = ["Policy", "PolicyResult", "BatchResult", "PolicyInputError"]
