"""Rollout videos as animated GIFs (PIL only), with the policy's motion text under each frame.

Why GIF: it needs no ffmpeg (the eval environment may have none), plays in every browser and in a README, and a
LIBERO episode at 256 px stays a few MB. The caption row shows what the policy said it would do at that step,
which is the paper's point (motion as language) made visible.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from PIL import Image, ImageDraw

from motionvla_jax.atomic import atomic_path


def caption(frame: np.ndarray, text: str, height: int = 14) -> np.ndarray:
    """The frame with a black strip below it holding ``text`` (PIL's built-in font)."""
    h, w, _ = frame.shape
    canvas = Image.new("RGB", (w, h + height), (0, 0, 0))
    canvas.paste(Image.fromarray(frame, "RGB"), (0, 0))
    if text:
        ImageDraw.Draw(canvas).text((2, h + 1), text, fill=(255, 255, 255))
    return np.asarray(canvas)


def write_gif(path: str, frames: Sequence[np.ndarray], fps: float) -> None:
    """Writes ``frames`` (uint8 [H, W, 3], same shape) as a looping GIF at ``fps`` (atomically)."""
    if not frames:
        raise ValueError(f"{path}: no frames to write")
    images = [Image.fromarray(f, "RGB") for f in frames]
    with atomic_path(path, suffix=".gif") as tmp:
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:],
                       duration=max(20, round(1000 / fps)), loop=0)


def write_episode(path: str, frames: Sequence[np.ndarray], motions: Sequence[str], fps: float) -> None:
    """One rollout: frame t captioned with the motion the policy generated at step t (the last frame has none)."""
    write_gif(path, [caption(f, m) for f, m in zip(frames, [*motions, ""])], fps)
