"""The fused DINOv2 + SigLIP backbone: both towers on the same uint8 image, features joined on channels.

DINO first, then SigLIP, as Prismatic's ``dinosiglip`` backbone (1024 + 1152 = 2176 at full size);
each tower applies its own pixel normalization. Both must cut the image into the same patch grid.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from motionvla_jax.models.vision import ViT, ViTConfig
from motionvla_jax.parallel.rules import constrain


def check_fusable(dino: ViTConfig, siglip: ViTConfig) -> None:
    """Both towers must see the same image size and produce the same patch grid."""
    if dino.image_size != siglip.image_size or dino.grid != siglip.grid:
        raise ValueError(
            f"fused backbone needs one image size and patch grid: DINO {dino.image_size}px grid {dino.grid}, "
            f"SigLIP {siglip.image_size}px grid {siglip.grid}"
        )


class FusedBackbone(nnx.Module):
    """uint8 ``[B, H, W, 3]`` -> ``[B, num_patches, dino.width + siglip.width]``."""

    def __init__(self, dino: ViTConfig, siglip: ViTConfig, *, rngs: nnx.Rngs):
        check_fusable(dino, siglip)
        self.dino = ViT(dino, rngs=rngs)
        self.siglip = ViT(siglip, rngs=rngs)

    @property
    def width(self) -> int:
        return self.dino.cfg.width + self.siglip.cfg.width

    @property
    def num_patches(self) -> int:
        return self.dino.cfg.num_patches

    def __call__(self, images: jax.Array) -> jax.Array:
        dino = self.dino(images)
        siglip = self.siglip(images)
        # Towers may compute in different dtypes (e.g. an fp32 vision tower under a bf16 LLM).
        dtype = jnp.promote_types(dino.dtype, siglip.dtype)
        fused = jnp.concatenate([dino.astype(dtype), siglip.astype(dtype)], axis=-1)
        return constrain(fused, ("batch", "length", "embed"))
