"""The one error type of the motion package."""

from __future__ import annotations


class MotionInputError(ValueError):
    """Bad input to the labeler: the message names the source, episode, step and field."""


def where(source: str | None, episode: int | None = None, step: int | None = None, field: str | None = None) -> str:
    """`file.npz, episode 3, step 17, field 'actions'` (the parts that are known)."""
    parts = [source or "<array>"]
    if episode is not None:
        parts.append(f"episode {episode}")
    if step is not None:
        parts.append(f"step {step}")
    if field is not None:
        parts.append(f"field {field!r}")
    return ", ".join(parts)
