"""Image preparation for training and evaluation: resize to a square, and the OpenVLA training augmentation.

Training (REFERENCE_ALGORITHMS.md §2.4): random resized crop with area scale 0.9 and aspect ratio 1, then brightness
±0.2, contrast [0.8, 1.2], saturation [0.8, 1.2] and hue ±0.05, each clipped to the valid range. Evaluation is a plain
resize. Everything runs on PIL's C loops with lookup tables, so one 224 px sample costs about a millisecond:
- evaluation resizes with Lanczos; training crops and resizes in one bilinear step (PIL ``resize(box=...)``);
- brightness and contrast are per-channel affine maps, composed into one 768-entry table; the contrast mean is taken
  from the channel histograms after brightness, as TF's ``adjust_contrast`` takes it from the brightened image;
- saturation and hue are one 3x3 color matrix in YIQ space (chroma scaled and turned around the gray axis): exactly
  torchvision's luma-blend saturation, and a close linear stand-in for TF's HSV hue shift, at a tenth of the cost of
  PIL's HSV round trip (about 0.2 ms instead of 3.7 ms at 224 px).
Randomness comes only from the ``np.random.Generator`` passed in, so a per-record seed makes every sample reproducible.
"""

from __future__ import annotations

import dataclasses
import io
import math

import numpy as np
from PIL import Image


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
    """Ranges of the training augmentation; the defaults are OpenVLA's."""

    crop_scale: float = 0.9  # area of the crop as a fraction of the image
    crop_ratio: float = 1.0  # width / height of the crop relative to the image's
    brightness: float = 0.2  # additive delta in [-b, b] on the [0, 1] scale
    contrast: tuple[float, float] = (0.8, 1.2)
    saturation: tuple[float, float] = (0.8, 1.2)
    hue: float = 0.05  # hue shift in [-h, h] turns

    def __post_init__(self):
        if not 0.0 < self.crop_scale <= 1.0:
            raise ValueError(f"AugmentConfig.crop_scale must be in (0, 1], got {self.crop_scale}")
        if self.crop_ratio <= 0 or self.crop_scale / self.crop_ratio > 1.0 or self.crop_scale * self.crop_ratio > 1.0:
            raise ValueError(
                f"AugmentConfig.crop_ratio={self.crop_ratio} with crop_scale={self.crop_scale} gives a crop larger "
                "than the image"
            )
        if not 0.0 <= self.brightness <= 1.0:
            raise ValueError(f"AugmentConfig.brightness must be in [0, 1], got {self.brightness}")
        for name in ("contrast", "saturation"):
            lo, hi = getattr(self, name)
            if not 0.0 <= lo <= hi:
                raise ValueError(f"AugmentConfig.{name} must be a range 0 <= lo <= hi, got {(lo, hi)}")
        if not 0.0 <= self.hue <= 0.5:
            raise ValueError(f"AugmentConfig.hue must be in [0, 0.5], got {self.hue}")


@dataclasses.dataclass(frozen=True)
class AugmentParams:
    """One draw of the augmentation: the crop box in fractions of the image, and the four photometric factors."""

    crop: tuple[float, float, float, float]  # (left, top, right, bottom), fractions of width / height
    brightness: float
    contrast: float
    saturation: float
    hue: float


IDENTITY = AugmentParams(crop=(0.0, 0.0, 1.0, 1.0), brightness=0.0, contrast=1.0, saturation=1.0, hue=0.0)


def sample_params(rng: np.random.Generator, config: AugmentConfig) -> AugmentParams:
    """Draws one augmentation; the order of draws is fixed so a seed always gives the same parameters."""
    crop_h = math.sqrt(config.crop_scale / config.crop_ratio)
    crop_w = math.sqrt(config.crop_scale * config.crop_ratio)
    top = float(rng.uniform(0.0, 1.0 - crop_h))
    left = float(rng.uniform(0.0, 1.0 - crop_w))
    return AugmentParams(
        crop=(left, top, left + crop_w, top + crop_h),
        brightness=float(rng.uniform(-config.brightness, config.brightness)),
        contrast=float(rng.uniform(*config.contrast)),
        saturation=float(rng.uniform(*config.saturation)),
        hue=float(rng.uniform(-config.hue, config.hue)),
    )


def decode_image(data: bytes | np.ndarray, size: int | None = None) -> Image.Image:
    """PNG/JPEG bytes or a uint8 [H, W, 3] array -> RGB PIL image. ``size`` lets JPEG decode at a reduced scale.

    Raises whatever PIL raises for bytes that are no image; the caller names the dataset/episode/step.
    """
    if isinstance(data, np.ndarray):
        if data.dtype != np.uint8 or data.ndim != 3 or data.shape[-1] != 3:
            raise ValueError(f"image array must be uint8 [H, W, 3], got {data.dtype} {data.shape}")
        return Image.fromarray(data, "RGB")
    image = Image.open(io.BytesIO(bytes(data)))
    if size is not None and image.format == "JPEG":
        image.draft("RGB", (size, size))  # DCT-domain downscale: decoding a large JPEG gets several times cheaper
    image.load()
    return image if image.mode == "RGB" else image.convert("RGB")


def resize(image: Image.Image, size: int) -> Image.Image:
    """Evaluation resize: the whole image to a square (no aspect preservation, OpenVLA's resize-naive), Lanczos."""
    if image.size == (size, size):
        return image
    return image.resize((size, size), Image.Resampling.LANCZOS)


def crop_resize(image: Image.Image, size: int, box: tuple[float, float, float, float]) -> Image.Image:
    """Training crop: a box (pixels) resampled to a square in one bilinear step (antialiased when shrinking).

    OpenVLA resizes with Lanczos and then crops with bilinear ``crop_and_resize``; one bilinear step from the
    source costs a third of a Lanczos one and resamples the pixels once instead of twice.
    """
    return image.resize((size, size), Image.Resampling.BILINEAR, box=box)


def _brightness_contrast_table(image: Image.Image, brightness: float, contrast: float) -> list[int]:
    """One 768-entry table doing clip(x + b), then clip((y - mean_c) * f + mean_c) per channel."""
    levels = np.arange(256, dtype=np.float64)
    brightened = np.clip(levels + brightness * 255.0, 0.0, 255.0)
    hist = np.asarray(image.histogram(), dtype=np.float64).reshape(3, 256)
    means = hist @ brightened / hist.sum(axis=1)  # per-channel mean of the brightened image, from its histogram
    table = np.clip((brightened[None, :] - means[:, None]) * contrast + means[:, None], 0.0, 255.0)
    return np.rint(table).astype(np.int64).reshape(-1).tolist()


# RGB -> YIQ (NTSC); Y is the luma that a grayscale image keeps.
_RGB_TO_YIQ = np.array(
    [[0.299, 0.587, 0.114], [0.595716, -0.274453, -0.321263], [0.211456, -0.522591, 0.311135]], dtype=np.float64
)
_YIQ_TO_RGB = np.linalg.inv(_RGB_TO_YIQ)


def color_matrix(saturation: float, hue: float) -> np.ndarray:
    """3x3 RGB matrix that scales chroma by ``saturation`` and turns it by ``hue`` turns around the gray axis.

    Scaling the (I, Q) chroma is exactly a blend with the luma-gray image (torchvision's saturation); turning it
    approximates HSV's hue shift (measured within 0.025 turns of it for |hue| <= 0.05), as one linear map that PIL
    applies in C. The sign is chosen so that a positive ``hue`` moves red towards green, as in HSV.
    """
    angle = -2.0 * math.pi * hue
    cos, sin = math.cos(angle), math.sin(angle)
    chroma = np.array([[1.0, 0.0, 0.0], [0.0, cos, -sin], [0.0, sin, cos]]) * np.array([1.0, saturation, saturation])
    return _YIQ_TO_RGB @ chroma @ _RGB_TO_YIQ


def photometric(image: Image.Image, params: AugmentParams) -> Image.Image:
    """Brightness, contrast, then saturation and hue (one color matrix), each result rounded and clipped to uint8."""
    if params.brightness != 0.0 or params.contrast != 1.0:
        image = image.point(_brightness_contrast_table(image, params.brightness, params.contrast))
    if params.saturation != 1.0 or params.hue != 0.0:
        matrix = np.zeros((3, 4))
        matrix[:, :3] = color_matrix(params.saturation, params.hue)
        image = image.convert("RGB", tuple(matrix.reshape(-1).tolist()))
    return image


def prepare_image(image: Image.Image, size: int, params: AugmentParams | None) -> np.ndarray:
    """Resize (evaluation, ``params=None``) or crop-resize + photometric augmentation (training) -> uint8 [S, S, 3]."""
    if params is None:
        return np.asarray(resize(image, size))
    left, top, right, bottom = params.crop
    box = (left * image.width, top * image.height, right * image.width, bottom * image.height)
    return np.asarray(photometric(crop_resize(image, size, box), params))
