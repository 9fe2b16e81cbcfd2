"""Environment-side image steps, applied before the policy sees a frame.

Why only these: the model-side preparation (resize to the trained size, OpenVLA's centre crop when the checkpoint
trained with crop augmentation) is the policy's job, done by the training pipeline's own code (``data/augment.py``,
see docs/policy.md), so evaluation images go through the same code as training images by construction. What is
left is what the *environment* differs in from the recorded data:
- LIBERO renders upside down relative to the RLDS release: a 180° rotation (both axes), as OpenVLA's client does;
- RLDS stores JPEG frames, so the live frame takes one JPEG round trip (TF ``encode_jpeg``'s default quality 95);
- MiniVLA's SimplerEnv client shrinks the frame to 128 px first to imitate Bridge's low-resolution source.
"""

from __future__ import annotations

import io

import numpy as np
from PIL import Image

from motionvla_client.errors import EvalError
from motionvla_jax.data.augment import resize as lanczos_square  # pure PIL; no jax


def check_image(image: np.ndarray, source: str) -> np.ndarray:
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 3 or image.shape[-1] != 3:
        desc = f"{image.dtype} {list(image.shape)}" if isinstance(image, np.ndarray) else type(image).__name__
        raise EvalError(f"{source}: expected a uint8 [H, W, 3] image, got {desc}")
    return image


def rotate180(image: np.ndarray) -> np.ndarray:
    """Flip both spatial axes (LIBERO's camera -> the upright RLDS view); a contiguous copy."""
    return np.ascontiguousarray(image[::-1, ::-1])


def jpeg_roundtrip(image: np.ndarray, quality: int = 95) -> np.ndarray:
    """Encode to JPEG and decode again, as the recorded RLDS frames were."""
    buf = io.BytesIO()
    Image.fromarray(image, "RGB").save(buf, format="JPEG", quality=quality)
    buf.seek(0)
    return np.asarray(Image.open(buf).convert("RGB"))


def resize_square(image: np.ndarray, size: int) -> np.ndarray:
    """Lanczos resize of the whole frame to size x size (the training pipeline's evaluation resize)."""
    return np.asarray(lanczos_square(Image.fromarray(image, "RGB"), size))
