"""Training augmentation and evaluation resize: determinism, ranges, and per-pixel references for the fast paths."""

import colorsys
import io
import math

import numpy as np
import pytest
from PIL import Image

from motionvla_jax.data import augment as A


def _image(h=48, w=64, seed=0) -> Image.Image:
    rng = np.random.default_rng(seed)
    # Smooth colors plus noise, so every channel and hue is represented.
    y, x = np.mgrid[0:h, 0:w]
    base = np.stack([x / w, y / h, 1 - x / w], axis=-1) * 200 + rng.integers(0, 55, (h, w, 3))
    return Image.fromarray(base.astype(np.uint8), "RGB")


def test_params_are_deterministic_by_seed_and_in_range():
    cfg = A.AugmentConfig()
    a = A.sample_params(np.random.default_rng(7), cfg)
    b = A.sample_params(np.random.default_rng(7), cfg)
    c = A.sample_params(np.random.default_rng(8), cfg)
    assert a == b and a != c
    draws = [A.sample_params(np.random.default_rng(s), cfg) for s in range(400)]
    side = math.sqrt(0.9)
    for p in draws:
        left, top, right, bottom = p.crop
        assert right - left == pytest.approx(side) and bottom - top == pytest.approx(side)  # area 0.9, square
        assert 0.0 <= left and right <= 1.0 + 1e-12 and 0.0 <= top and bottom <= 1.0 + 1e-12
        assert -0.2 <= p.brightness <= 0.2 and 0.8 <= p.contrast <= 1.2
        assert 0.8 <= p.saturation <= 1.2 and -0.05 <= p.hue <= 0.05
    lefts = np.array([p.crop[0] for p in draws])
    assert lefts.min() < 0.01 and lefts.max() > (1 - side) - 0.01  # the offset spans its whole range
    assert np.mean([p.brightness for p in draws]) == pytest.approx(0.0, abs=0.02)


def test_config_rejects_bad_ranges():
    with pytest.raises(ValueError, match="crop_scale"):
        A.AugmentConfig(crop_scale=1.5)
    with pytest.raises(ValueError, match="contrast"):
        A.AugmentConfig(contrast=(1.2, 0.8))
    with pytest.raises(ValueError, match="hue"):
        A.AugmentConfig(hue=0.7)


def test_eval_path_is_a_plain_resize_and_identity_params_match_it():
    image = _image()
    out = A.prepare_image(image, 224, None)
    assert out.shape == (224, 224, 3) and out.dtype == np.uint8
    np.testing.assert_array_equal(out, np.asarray(image.resize((224, 224), Image.Resampling.LANCZOS)))
    # The identity augmentation is the training path's plain (bilinear) resize of the whole image.
    bilinear = np.asarray(image.resize((224, 224), Image.Resampling.BILINEAR))
    np.testing.assert_array_equal(A.prepare_image(image, 224, A.IDENTITY), bilinear)
    square = Image.fromarray(out)
    assert A.resize(square, 224) is square  # already the target size: no resampling at all


def test_training_path_keeps_size_and_changes_the_image_deterministically():
    image = _image()
    params = A.sample_params(np.random.default_rng(3), A.AugmentConfig())
    out = A.prepare_image(image, 224, params)
    assert out.shape == (224, 224, 3) and out.dtype == np.uint8
    np.testing.assert_array_equal(out, A.prepare_image(image, 224, params))
    assert not np.array_equal(out, A.prepare_image(image, 224, None))


def test_crop_only_matches_resizing_the_cropped_region():
    image = _image(64, 64)
    params = A.AugmentParams(crop=(0.25, 0.0, 0.75, 0.5), brightness=0.0, contrast=1.0, saturation=1.0, hue=0.0)
    out = A.prepare_image(image, 32, params)
    expected = image.crop((16, 0, 48, 32)).resize((32, 32), Image.Resampling.BILINEAR)
    # Resampling a box inside the full image may read a few pixels past the box edge; the interior must agree.
    np.testing.assert_allclose(out[4:-4, 4:-4].astype(int), np.asarray(expected)[4:-4, 4:-4].astype(int), atol=2)


def _reference_brightness_contrast(array: np.ndarray, brightness: float, contrast: float) -> np.ndarray:
    """Per pixel, per channel, in loops: clip(x + b), then clip((y - mean_c) * f + mean_c), rounded."""
    h, w, _ = array.shape
    bright = np.zeros((h, w, 3))
    for i in range(h):
        for j in range(w):
            for c in range(3):
                bright[i, j, c] = min(max(float(array[i, j, c]) + brightness * 255.0, 0.0), 255.0)
    out = np.zeros((h, w, 3), dtype=np.uint8)
    for c in range(3):
        mean = sum(bright[i, j, c] for i in range(h) for j in range(w)) / (h * w)
        for i in range(h):
            for j in range(w):
                out[i, j, c] = round(min(max((bright[i, j, c] - mean) * contrast + mean, 0.0), 255.0))
    return out


@pytest.mark.parametrize("brightness,contrast", [(0.15, 1.0), (-0.2, 1.2), (0.05, 0.8), (0.2, 1.15)])
def test_brightness_contrast_table_equals_per_pixel_reference(brightness, contrast):
    image = _image(12, 10, seed=1)
    params = A.AugmentParams(crop=(0, 0, 1, 1), brightness=brightness, contrast=contrast, saturation=1.0, hue=0.0)
    fast = np.asarray(A.photometric(image, params)).astype(int)
    ref = _reference_brightness_contrast(np.asarray(image), brightness, contrast).astype(int)
    assert np.abs(fast - ref).max() <= 1  # only x.5 rounding ties may differ


def _reference_color(array: np.ndarray, saturation: float, hue: float) -> np.ndarray:
    """Per pixel: RGB -> YIQ, scale and turn (I, Q), back to RGB, rounded and clipped."""
    out = np.zeros_like(array)
    angle = -2 * math.pi * hue
    for i in range(array.shape[0]):
        for j in range(array.shape[1]):
            r, g, b = (float(v) for v in array[i, j])
            y = 0.299 * r + 0.587 * g + 0.114 * b
            ci = 0.595716 * r - 0.274453 * g - 0.321263 * b
            cq = 0.211456 * r - 0.522591 * g + 0.311135 * b
            ci, cq = (saturation * (math.cos(angle) * ci - math.sin(angle) * cq),
                      saturation * (math.sin(angle) * ci + math.cos(angle) * cq))
            rgb = np.linalg.solve(A._RGB_TO_YIQ, np.array([y, ci, cq]))
            out[i, j] = np.clip(np.rint(rgb), 0, 255)
    return out


@pytest.mark.parametrize("saturation,hue", [(1.2, 0.0), (0.8, 0.03), (1.0, -0.05), (1.1, 0.05)])
def test_color_matrix_equals_per_pixel_reference(saturation, hue):
    image = _image(10, 9, seed=2)
    params = A.AugmentParams(crop=(0, 0, 1, 1), brightness=0.0, contrast=1.0, saturation=saturation, hue=hue)
    fast = np.asarray(A.photometric(image, params)).astype(int)
    assert np.abs(fast - _reference_color(np.asarray(image), saturation, hue).astype(int)).max() <= 1


def test_zero_saturation_is_luma_gray_and_hue_turns_like_hsv():
    image = _image(8, 8)
    gray = np.asarray(A.photometric(image, A.AugmentParams((0, 0, 1, 1), 0.0, 1.0, 0.0, 0.0))).astype(int)
    assert np.abs(gray - gray[..., :1]).max() <= 1
    luma = np.asarray(image).astype(float) @ np.array([0.299, 0.587, 0.114])
    assert np.abs(gray[..., 0] - luma).max() <= 1
    for color in [(200, 50, 50), (50, 200, 60), (60, 60, 200), (180, 150, 40)]:
        h0 = colorsys.rgb_to_hsv(*(np.array(color) / 255))[0]
        for hue in (0.05, -0.05):
            moved = np.clip(A.color_matrix(1.0, hue) @ (np.array(color) / 255), 0, 1)
            shift = (colorsys.rgb_to_hsv(*moved)[0] - h0 + 0.5) % 1 - 0.5
            assert np.sign(shift) == np.sign(hue) and abs(shift - hue) < 0.03


def test_decode_image_from_png_jpeg_and_arrays():
    array = np.asarray(_image(40, 50))
    for fmt in ("PNG", "JPEG"):
        buf = io.BytesIO()
        Image.fromarray(array).save(buf, fmt)
        decoded = A.decode_image(buf.getvalue(), size=224)
        assert decoded.mode == "RGB" and decoded.size == (50, 40)
        if fmt == "PNG":
            np.testing.assert_array_equal(np.asarray(decoded), array)
    np.testing.assert_array_equal(np.asarray(A.decode_image(array)), array)
    with pytest.raises(OSError):
        A.decode_image(b"not an image at all")
    with pytest.raises(ValueError, match="uint8"):
        A.decode_image(array.astype(np.float32))
