"""Our ViT towers on their own: pixel normalization vs the HF processors, patches, configs, precision, axes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from motionvla_jax.models.fused import FusedBackbone
from motionvla_jax.models.projector import Projector
from motionvla_jax.models.vision import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    ViT,
    ViTConfig,
    ViTInputError,
    normalize_pixels,
    patchify,
)
from motionvla_jax.models.stack import stack_size
from motionvla_jax.parallel.rules import variable_logical_axes


def filled_randomly(factory, seed=0):
    """``factory()``'s module with seeded numpy weights: N(0, 0.02), scales 1 + N(0, 0.1).

    Built abstractly, so none of the per-shape XLA programs of an eager random init is compiled
    (tens of seconds on 2 cores for a tiny VLA); the layers' own init runs in the other tests.
    """
    model = nnx.eval_shape(factory)
    rng = np.random.default_rng(seed)

    def fill(path, var):
        like = var.get_value()
        value = rng.standard_normal(like.shape)
        value = 1.0 + 0.1 * value if path[-1] in ("scale", "gamma") else 0.02 * value
        return path, var.replace(jnp.asarray(value, like.dtype))

    nnx.update(model, nnx.from_flat_state([fill(p, v) for p, v in nnx.to_flat_state(nnx.state(model))]))
    return model


def _images(n, size, seed=0):
    return np.random.default_rng(seed).integers(0, 256, size=(n, size, size, 3), dtype=np.uint8)


def _forward(module, x):
    return nnx.jit(lambda m, x: m(x))(module, x)


def test_pixel_normalization_matches_hf_processors_on_uint8():
    transformers = pytest.importorskip("transformers")
    images = _images(3, 28)
    processors = {
        "siglip-tiny": transformers.SiglipImageProcessorPil(do_resize=False),
        "dinov2-tiny": transformers.BitImageProcessorPil(
            do_resize=False, do_center_crop=False, image_mean=list(IMAGENET_MEAN), image_std=list(IMAGENET_STD)
        ),
    }
    for preset, processor in processors.items():
        cfg = ViTConfig.preset(preset)
        theirs = processor(list(images), return_tensors="np")["pixel_values"].transpose(0, 2, 3, 1)
        ours = np.asarray(normalize_pixels(jnp.asarray(images), cfg.pixel_mean, cfg.pixel_std))
        np.testing.assert_allclose(ours, theirs, atol=1e-6, rtol=0)
    # the two towers really normalize differently
    assert not np.allclose(normalize_pixels(images, IMAGENET_MEAN, IMAGENET_STD), normalize_pixels(images, (0.5,) * 3, (0.5,) * 3))


def test_patchify_matches_a_per_patch_loop():
    x = np.random.default_rng(0).normal(size=(2, 21, 14, 3)).astype(np.float32)
    p = 7
    ours = np.asarray(patchify(jnp.asarray(x), p))
    expected = []
    for b in range(2):
        row = []
        for i in range(21 // p):
            for j in range(14 // p):
                row.append(x[b, i * p : (i + 1) * p, j * p : (j + 1) * p, :].reshape(-1))
        expected.append(row)
    np.testing.assert_array_equal(ours, np.asarray(expected))


def test_tower_output_is_patch_tokens_of_the_feature_block():
    cfg = ViTConfig.preset("dinov2-tiny")
    tower = ViT(cfg, rngs=nnx.Rngs(0))
    assert stack_size(tower.blocks) == cfg.depth - 1  # the last block is never built or run
    assert stack_size(nnx.eval_shape(lambda: ViT(cfg.replace(depth=4), rngs=nnx.Rngs(0))).blocks) == 3
    assert tower.blocks.mlp.fc1.kernel[...].shape == (cfg.depth - 1, cfg.width, cfg.mlp)  # stacked [layers, ...]
    out = _forward(tower, _images(2, 28))
    assert out.shape == (2, cfg.num_patches, cfg.width) and out.dtype == jnp.float32
    # prefix tokens are dropped: a change to CLS/registers only shows through attention, never as rows
    assert tower.cls_token[...].shape == (1, cfg.width) and tower.reg_tokens[...].shape == (4, cfg.width)


@pytest.mark.parametrize(
    "changes, message",
    [
        (dict(image_size=30), "multiple of patch_size"),
        (dict(heads=3), "multiple of heads"),
        (dict(feature_block=2), "outside a 2-block encoder"),
        (dict(pixel_std=(0.5, 0.0, 0.5)), "pixel_std must be positive"),
        (dict(dtype="float8"), "ViTConfig.dtype"),
        (dict(remat="sometimes"), "ViTConfig.remat"),
        (dict(registers=-1), "registers"),
    ],
)
def test_config_validation_names_the_field(changes, message):
    with pytest.raises(ValueError, match=message):
        ViTConfig.preset("siglip-tiny", **changes)
    with pytest.raises(ValueError, match="unknown ViT preset"):
        ViTConfig.preset("vit-huge")


def test_bad_images_get_a_clear_error():
    tower = filled_randomly(lambda: ViT(ViTConfig.preset("siglip-tiny"), rngs=nnx.Rngs(0)))
    with pytest.raises(ViTInputError, match=r"images \[B, 28, 28, 3\], got \(2, 32, 32, 3\)"):
        tower(_images(2, 32))
    with pytest.raises(ViTInputError, match="uint8"):
        tower(_images(2, 28).astype(np.float32))


def test_remat_gives_the_same_loss_and_gradients():
    base = ViTConfig.preset("siglip-tiny")
    images = _images(2, 28)

    def loss_and_grads(tower):
        return nnx.value_and_grad(lambda t: jnp.mean(t(images).astype(jnp.float32) ** 2))(tower)

    loss, grads = nnx.jit(loss_and_grads)(filled_randomly(lambda: ViT(base, rngs=nnx.Rngs(0)), seed=3))
    for changes in ({"remat": "full"}, {"scan_layers": False}):  # remat in the scanned body; the unrolled blocks
        other = filled_randomly(lambda: ViT(base.replace(**changes), rngs=nnx.Rngs(0)), seed=3)
        loss_r, grads_r = nnx.jit(loss_and_grads)(other)
        np.testing.assert_allclose(float(loss_r), float(loss), rtol=1e-6)
        for a, b in zip(jax.tree.leaves(grads), jax.tree.leaves(grads_r), strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6)
    # bf16 compute of the whole VLA, towers included, is checked in test_vla


def test_every_vision_parameter_names_its_axes():
    fused = nnx.eval_shape(
        lambda: FusedBackbone(ViTConfig.preset("dinov2-tiny"), ViTConfig.preset("siglip-tiny"), rngs=nnx.Rngs(0))
    )
    proj = nnx.eval_shape(lambda: Projector(fused.width, 16, rngs=nnx.Rngs(0)))
    for module in (fused, proj):
        for path, var in nnx.to_flat_state(nnx.state(module, nnx.Param)):
            axes = variable_logical_axes(var)
            assert axes is not None and len(axes) == var.get_value().ndim, path


def test_fused_backbone_concatenates_dino_then_siglip():
    dino, sig = ViTConfig.preset("dinov2-tiny"), ViTConfig.preset("siglip-tiny")
    fused = filled_randomly(lambda: FusedBackbone(dino, sig, rngs=nnx.Rngs(0)))
    images = _images(2, 28, seed=1)
    out, alone_dino, alone_siglip = nnx.jit(lambda f, x: (f(x), f.dino(x), f.siglip(x)))(fused, images)
    assert out.shape == (2, 16, dino.width + sig.width) and fused.width == 64
    np.testing.assert_array_equal(np.asarray(out[..., : dino.width]), np.asarray(alone_dino))
    np.testing.assert_array_equal(np.asarray(out[..., dino.width :]), np.asarray(alone_siglip))
    with pytest.raises(ValueError, match="one image size and patch grid"):
        FusedBackbone(dino, sig.replace(image_size=35), rngs=nnx.Rngs(0))


def test_projector_matches_torch_linear_gelu_linear_gelu_linear():
    torch = pytest.importorskip("torch")
    proj = filled_randomly(lambda: Projector(8, 6, rngs=nnx.Rngs(0)), seed=2)  # biases non-zero too
    assert (proj.fc1.kernel[...].shape, proj.fc2.kernel[...].shape, proj.fc3.kernel[...].shape) == ((8, 32), (32, 6), (6, 6))
    # Prismatic FusedMLPProjector, on our weights
    ref = torch.nn.Sequential(
        torch.nn.Linear(8, 32), torch.nn.GELU(), torch.nn.Linear(32, 6), torch.nn.GELU(), torch.nn.Linear(6, 6)
    )
    with torch.no_grad():
        for layer, ours in zip((ref[0], ref[2], ref[4]), (proj.fc1, proj.fc2, proj.fc3), strict=True):
            layer.weight.copy_(torch.from_numpy(np.asarray(ours.kernel[...]).T.copy()))
            layer.bias.copy_(torch.from_numpy(np.array(ours.bias[...])))
        x = np.random.default_rng(0).normal(size=(2, 3, 8)).astype(np.float32) * 3
        expected = ref(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(np.asarray(_forward(proj, jnp.asarray(x))), expected, atol=1e-5)
