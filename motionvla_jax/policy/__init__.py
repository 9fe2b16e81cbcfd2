"""Policy room: a checkpoint as a callable policy (constrained decoding, motion override) and its openpi server.

The names below load on first use (PEP 562), so importing the room, e.g. for its CLI, does not start jax:
``motionvla --help`` stays fast.
"""

__all__ = ["Policy", "PolicyResult", "BatchResult", "PolicyInputError"]


def __getattr__(name: str):
    if name in __all__:
        from motionvla_jax.policy import policy

        return getattr(policy, name)
    raise AttributeError(f"module 'motionvla_jax.policy' has no attribute {name!r}")
