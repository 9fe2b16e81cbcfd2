"""Plain pre-LN vision transformers (SigLIP So400m/14 and DINOv2-L/14 with registers) in Flax NNX.

One module serves both towers; the config says which parts exist (class token, registers, LayerScale)
and which pixel normalization the tower was trained with. Inputs are uint8 images; the output is the
patch tokens after the feature block (the second-to-last block, as Prismatic takes them with timm's
``get_intermediate_layers``), without the final norm and without prefix tokens. Blocks after the
feature block and the final norm are never built: nothing reads them.

Position embeddings follow timm's ``no_embed_class`` layout: one learned row per patch, added to the
patch tokens only; CLS and registers are prepended afterwards and carry none. The importer folds the
CLS row of an HF DINOv2 table into the class token, which is the same function (see convert.dinov2).

The blocks are one stacked module (``models.stack``, params ``[layers, ...]``) run by ``lax.scan``.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
from flax import nnx

from motionvla_jax.models.config_base import PrecisionMixin, RematPolicy
from motionvla_jax.models.layers import LayerNorm, Linear, gelu_exact, make_param
from motionvla_jax.models.stack import run_stack, stacked
from motionvla_jax.parallel.rules import constrain

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
INCEPTION_MEAN = (0.5, 0.5, 0.5)
INCEPTION_STD = (0.5, 0.5, 0.5)


class ViTInputError(ValueError):
    """Images that a vision tower cannot take (wrong rank, size, channels or dtype)."""


@dataclasses.dataclass(frozen=True)
class ViTConfig(PrecisionMixin):
    PRESET_KIND: ClassVar[str] = "ViT"

    image_size: int
    patch_size: int
    width: int
    depth: int  # blocks of the full encoder (the checkpoint's depth), not only the ones we run
    heads: int
    mlp: int
    class_token: bool
    registers: int
    layer_scale: bool
    pixel_mean: tuple[float, float, float]
    pixel_std: tuple[float, float, float]
    feature_block: int = -2  # python index of the block whose output is the feature
    eps: float = 1e-6
    layer_scale_init: float = 1e-5
    dtype: str = "float32"  # compute dtype
    param_dtype: str = "float32"  # master weights
    remat: RematPolicy = "none"
    scan_layers: bool = True  # one lax.scan over the stacked blocks; False: the same params, unrolled

    def __post_init__(self):
        for name in ("image_size", "patch_size", "width", "depth", "heads", "mlp"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise ValueError(f"ViTConfig.{name} must be a positive int, got {value!r}")
        if self.image_size % self.patch_size:
            raise ValueError(
                f"ViTConfig.image_size={self.image_size} must be a multiple of patch_size={self.patch_size}"
            )
        if self.width % self.heads:
            raise ValueError(f"ViTConfig.width={self.width} must be a multiple of heads={self.heads}")
        if not isinstance(self.registers, int) or self.registers < 0:
            raise ValueError(f"ViTConfig.registers must be a non-negative int, got {self.registers!r}")
        if not -self.depth <= self.feature_block < self.depth:
            raise ValueError(f"ViTConfig.feature_block={self.feature_block} is outside a {self.depth}-block encoder")
        for name in ("pixel_mean", "pixel_std"):
            value = getattr(self, name)
            if len(value) != 3:
                raise ValueError(f"ViTConfig.{name} needs 3 channel values, got {value!r}")
        if min(self.pixel_std) <= 0:
            raise ValueError(f"ViTConfig.pixel_std must be positive, got {self.pixel_std}")
        if not self.eps > 0:
            raise ValueError(f"ViTConfig.eps must be positive, got {self.eps}")
        self.check_precision()

    @property
    def grid(self) -> tuple[int, int]:
        side = self.image_size // self.patch_size
        return side, side

    @property
    def num_patches(self) -> int:
        return self.grid[0] * self.grid[1]

    @property
    def num_prefix(self) -> int:
        return int(self.class_token) + self.registers

    @property
    def blocks_built(self) -> int:
        """Blocks up to and including the feature block."""
        return self.feature_block % self.depth + 1

    @classmethod
    def _fields_from_json(cls, data: dict) -> dict:
        """JSON turns the channel tuples into lists."""
        return {**data, **{k: tuple(data[k]) for k in ("pixel_mean", "pixel_std") if k in data}}


_SIGLIP = dict(class_token=False, registers=0, layer_scale=False, pixel_mean=INCEPTION_MEAN, pixel_std=INCEPTION_STD)
_DINO = dict(class_token=True, registers=4, layer_scale=True, pixel_mean=IMAGENET_MEAN, pixel_std=IMAGENET_STD)

# timm vit_so400m_patch14_siglip_224 and vit_large_patch14_reg4_dinov2 at 224 px; tiny ones for CPU tests.
VIT_PRESETS: dict[str, ViTConfig] = {
    "siglip-so400m-14": ViTConfig(image_size=224, patch_size=14, width=1152, depth=27, heads=16, mlp=4304, **_SIGLIP),
    "dinov2-l14-reg4": ViTConfig(image_size=224, patch_size=14, width=1024, depth=24, heads=16, mlp=4096, **_DINO),
    "siglip-tiny": ViTConfig(image_size=28, patch_size=7, width=40, depth=2, heads=4, mlp=72, **_SIGLIP),
    "dinov2-tiny": ViTConfig(image_size=28, patch_size=7, width=24, depth=2, heads=2, mlp=96, **_DINO),
}
ViTConfig._presets = VIT_PRESETS


def normalize_pixels(images: jax.Array, mean: tuple[float, ...], std: tuple[float, ...]) -> jax.Array:
    """uint8 ``[..., 3]`` -> float32 ``(x / 255 - mean) / std``, the HF/torchvision processor math."""
    x = images.astype(jnp.float32) * jnp.float32(1.0 / 255.0)
    return (x - jnp.asarray(mean, jnp.float32)) / jnp.asarray(std, jnp.float32)


def patchify(x: jax.Array, patch: int) -> jax.Array:
    """``[B, H, W, C]`` -> ``[B, (H/p)*(W/p), p*p*C]``, patches row-major, pixels (row, col, channel) inside."""
    b, h, w, c = x.shape
    x = x.reshape(b, h // patch, patch, w // patch, patch, c)
    return x.transpose(0, 1, 3, 2, 4, 5).reshape(b, (h // patch) * (w // patch), patch * patch * c)


class SelfAttention(nnx.Module):
    """Bidirectional multi-head attention with q/k/v/out biases; scores and softmax in float32."""

    def __init__(self, cfg: ViTConfig, *, rngs: nnx.Rngs):
        self.heads, self.head_dim = cfg.heads, cfg.width // cfg.heads
        common = dict(use_bias=True, dtype=cfg.compute_dtype, param_dtype=cfg.weight_dtype, rngs=rngs)
        self.q_proj = Linear(cfg.width, cfg.width, axes=("embed", "heads"), **common)
        self.k_proj = Linear(cfg.width, cfg.width, axes=("embed", "heads"), **common)
        self.v_proj = Linear(cfg.width, cfg.width, axes=("embed", "heads"), **common)
        self.o_proj = Linear(cfg.width, cfg.width, axes=("heads", "embed"), **common)

    def __call__(self, x: jax.Array) -> jax.Array:
        b, n, _ = x.shape
        split = (b, n, self.heads, self.head_dim)
        names = ("batch", "length", "heads", "head_dim")
        q = constrain(self.q_proj(x).reshape(split), names)
        k = constrain(self.k_proj(x).reshape(split), names)
        v = constrain(self.v_proj(x).reshape(split), names)
        scores = jnp.einsum("bqhd,bkhd->bhqk", q, k, preferred_element_type=jnp.float32) * (self.head_dim**-0.5)
        probs = jax.nn.softmax(scores, axis=-1).astype(v.dtype)
        out = jnp.einsum("bhqk,bkhd->bqhd", probs, v)
        return self.o_proj(out.reshape(b, n, self.heads * self.head_dim))


class MLP(nnx.Module):
    """Linear -> exact GELU -> Linear, both with bias."""

    def __init__(self, cfg: ViTConfig, *, rngs: nnx.Rngs):
        common = dict(use_bias=True, dtype=cfg.compute_dtype, param_dtype=cfg.weight_dtype, rngs=rngs)
        self.fc1 = Linear(cfg.width, cfg.mlp, axes=("embed", "mlp"), **common)
        self.fc2 = Linear(cfg.mlp, cfg.width, axes=("mlp", "embed"), **common)

    def __call__(self, x: jax.Array) -> jax.Array:
        return self.fc2(constrain(gelu_exact(self.fc1(x)), ("batch", "length", "mlp")))


class LayerScale(nnx.Module):
    """Per-channel residual-branch scale (DINOv2's ``gamma`` / HF ``lambda1``)."""

    def __init__(self, cfg: ViTConfig, *, rngs: nnx.Rngs):
        init = nnx.initializers.constant(cfg.layer_scale_init)
        self.gamma = make_param(init, rngs.params(), (cfg.width,), cfg.weight_dtype, ("norm",))

    def __call__(self, x: jax.Array) -> jax.Array:
        return x * self.gamma[...].astype(x.dtype)


class Block(nnx.Module):
    """Pre-LN block: ``x + ls1(attn(norm1(x)))`` then ``x + ls2(mlp(norm2(x)))``."""

    def __init__(self, cfg: ViTConfig, *, rngs: nnx.Rngs):
        norm = dict(eps=cfg.eps, dtype=cfg.compute_dtype, param_dtype=cfg.weight_dtype, rngs=rngs)
        self.norm1 = LayerNorm(cfg.width, **norm)
        self.attn = SelfAttention(cfg, rngs=rngs)
        self.norm2 = LayerNorm(cfg.width, **norm)
        self.mlp = MLP(cfg, rngs=rngs)
        self.ls1 = LayerScale(cfg, rngs=rngs) if cfg.layer_scale else None
        self.ls2 = LayerScale(cfg, rngs=rngs) if cfg.layer_scale else None

    def __call__(self, x: jax.Array) -> jax.Array:
        h = self.attn(self.norm1(x))
        x = constrain(x + (h if self.ls1 is None else self.ls1(h)), ("batch", "length", "embed"))
        h = self.mlp(self.norm2(x))
        return constrain(x + (h if self.ls2 is None else self.ls2(h)), ("batch", "length", "embed"))


class ViT(nnx.Module):
    """uint8 ``[B, H, W, 3]`` -> patch features ``[B, num_patches, width]`` of the feature block."""

    def __init__(self, cfg: ViTConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        pixels = cfg.patch_size * cfg.patch_size * 3
        self.patch_embed = Linear(
            pixels, cfg.width, axes=(None, "embed"), use_bias=True, dtype=cfg.compute_dtype,
            param_dtype=cfg.weight_dtype, rngs=rngs,
        )
        init = nnx.initializers.normal(stddev=0.02)
        self.pos_embed = make_param(init, rngs.params(), (cfg.num_patches, cfg.width), cfg.weight_dtype, (None, "embed"))
        self.cls_token = (
            make_param(init, rngs.params(), (1, cfg.width), cfg.weight_dtype, (None, "embed")) if cfg.class_token else None
        )
        self.reg_tokens = (
            make_param(init, rngs.params(), (cfg.registers, cfg.width), cfg.weight_dtype, (None, "embed"))
            if cfg.registers
            else None
        )
        self.blocks = stacked(lambda r: Block(cfg, rngs=r), cfg.blocks_built, rngs)  # params [layers, ...]

    def check_images(self, images: jax.Array) -> None:
        cfg = self.cfg
        want = (cfg.image_size, cfg.image_size, 3)
        if images.ndim != 4 or tuple(images.shape[1:]) != want:
            raise ViTInputError(f"vision tower expects images [B, {want[0]}, {want[1]}, 3], got {tuple(images.shape)}")
        if images.dtype != jnp.uint8:
            raise ViTInputError(f"vision tower expects uint8 images (it normalizes itself), got {images.dtype}")

    def __call__(self, images: jax.Array) -> jax.Array:
        cfg = self.cfg
        self.check_images(images)
        x = normalize_pixels(images, cfg.pixel_mean, cfg.pixel_std)
        x = self.patch_embed(patchify(x, cfg.patch_size))
        x = x + self.pos_embed[...].astype(x.dtype)
        prefix = [t[...] for t in (self.cls_token, self.reg_tokens) if t is not None]
        if prefix:
            b = x.shape[0]
            tokens = jnp.concatenate(prefix, axis=0).astype(x.dtype)
            x = jnp.concatenate([jnp.broadcast_to(tokens, (b, *tokens.shape)), x], axis=1)
        x = constrain(x, ("batch", "length", "embed"))
        x, _ = run_stack(
            self.blocks, lambda block, x, _: (block(x), None), x, remat=cfg.remat, scan=cfg.scan_layers
        )
        return x[:, cfg.num_prefix :]


def abstract_vit_state(cfg: ViTConfig):
    """The tower's parameter state as shapes and dtypes only (nothing allocated)."""
    return nnx.state(nnx.eval_shape(lambda: ViT(cfg, rngs=nnx.Rngs(0))), nnx.Param)


def vit_from_state(cfg: ViTConfig, state) -> ViT:
    """A ``ViT`` holding ``state`` (imported weights), without a random init of its own."""
    model = nnx.eval_shape(lambda: ViT(cfg, rngs=nnx.Rngs(0)))
    nnx.update(model, state)
    return model
