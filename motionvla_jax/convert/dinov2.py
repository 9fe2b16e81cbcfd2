"""DINOv2 with registers (HF ``Dinov2WithRegistersModel``) checkpoints -> our ViT (timm layout).

Position embeddings, the one real difference between the two layouts:
- HF (and the original facebookresearch code) stores ``position_embeddings [1, 1 + N, D]``: row 0 is
  added to CLS, rows 1.. to the patches, and the registers are inserted after CLS with none.
- timm (``no_embed_class=True``, what Prismatic runs) stores ``pos_embed [1, N, D]`` for the patches
  only; CLS and registers get none. timm's DINOv2 checkpoint filter folds row 0 into ``cls_token``.
Both compute the same function, and so do we: ``cls_token(ours) = cls_token + position_embeddings[0]``.

Resolution: checkpoints are trained at 518 px (37 x 37). HF keeps the 37 x 37 table and interpolates
it on every forward pass for other sizes (``interpolate_pos_encoding``: bicubic, antialias, patch rows
only; the CLS row is kept). timm, and we, resample the patch rows once at import to the model's grid
with the same filter, so a 224 px model holds a 16 x 16 table and runs no interpolation at all.
Skipped on purpose: ``mask_token`` (pretraining only), the final ``layernorm`` and blocks after the
feature block.
"""

from __future__ import annotations

import os
import re
from typing import Any

from motionvla_jax.convert.mapping import IDENTITY, TRANSPOSE, Rule, reshape_to
from motionvla_jax.convert.posemb import resample_pos_embed, square_grid
from motionvla_jax.convert.siglip import import_tower, ours_vs_hf, patch_conv, random_images, unused_blocks
from motionvla_jax.models.vision import IMAGENET_MEAN, IMAGENET_STD, ViTConfig

KIND = "dinov2"
VERIFY_TOLERANCE = 1e-4


class UnsupportedDinoConfigError(ValueError):
    """An HF config that is not a DINOv2-with-registers tower our ViT implements."""


def matches(cfg: dict) -> bool:
    return cfg.get("model_type") == "dinov2_with_registers"


def refusal(cfg: dict) -> str | None:
    """Why a config close to ours is not supported (for the error of ``convert.detect_kind``), or None."""
    if cfg.get("model_type") == "dinov2" or "Dinov2Model" in (cfg.get("architectures") or []):
        return ("a plain DINOv2 (Dinov2Model, model_type 'dinov2') is not supported: only DINOv2 with registers "
                "(Dinov2WithRegistersModel, model_type 'dinov2_with_registers', e.g. "
                "facebook/dinov2-with-registers-large), which is what the VLA's vision tower uses")
    return None


def config_from_hf(cfg: dict, *, source: str = "config.json", image_size: int | None = None, **overrides) -> ViTConfig:
    """Our ``ViTConfig`` for ``cfg``; ``image_size`` defaults to the checkpoint's (518 for real ones)."""
    if not matches(cfg):
        raise UnsupportedDinoConfigError(f"{source}: model_type {cfg.get('model_type')!r} is not dinov2_with_registers")
    if cfg.get("use_swiglu_ffn"):
        raise UnsupportedDinoConfigError(f"{source}: use_swiglu_ffn=true (ViT-g) is not supported")
    if cfg.get("hidden_act", "gelu") != "gelu":
        raise UnsupportedDinoConfigError(f"{source}: hidden_act {cfg.get('hidden_act')!r} is not exact gelu")
    if not cfg.get("qkv_bias", True):
        raise UnsupportedDinoConfigError(f"{source}: qkv_bias=false is not supported")
    if int(cfg.get("num_channels", 3)) != 3:
        raise UnsupportedDinoConfigError(f"{source}: num_channels {cfg.get('num_channels')} is not 3")
    try:
        width = int(cfg["hidden_size"])
        return ViTConfig(
            image_size=int(image_size or cfg.get("image_size", 518)),
            patch_size=int(cfg.get("patch_size", 14)),
            width=width,
            depth=int(cfg["num_hidden_layers"]),
            heads=int(cfg["num_attention_heads"]),
            mlp=int(width * float(cfg.get("mlp_ratio", 4))),  # HF sizes the MLP the same way
            class_token=True,
            registers=int(cfg.get("num_register_tokens", 4)),
            layer_scale=True,
            pixel_mean=IMAGENET_MEAN,
            pixel_std=IMAGENET_STD,
            eps=float(cfg.get("layer_norm_eps", 1e-6)),
            layer_scale_init=float(cfg.get("layerscale_value", 1.0)),
            **overrides,
        )
    except KeyError as err:
        raise UnsupportedDinoConfigError(f"{source}: missing field {err.args[0]!r}") from None


def weight_rules(cfg: ViTConfig, prefix: str = "") -> list[Rule]:
    emb, hf, ours = prefix + "embeddings.", prefix + "encoder.layer.{i}.", "blocks.{i}."
    rules = [
        Rule(emb + "patch_embeddings.projection.weight", "patch_embed.kernel", patch_conv(cfg)),
        Rule(emb + "patch_embeddings.projection.bias", "patch_embed.bias", IDENTITY),
        Rule(emb + "position_embeddings", "pos_embed", IDENTITY),  # prepared: patch rows, resampled
        Rule(emb + "cls_token", "cls_token", reshape_to(lambda s: (1, *s))),  # prepared: CLS row folded in
        Rule(emb + "register_tokens", "reg_tokens", reshape_to(lambda s: (1, *s))),
        Rule(hf + "layer_scale1.lambda1", ours + "ls1.gamma", IDENTITY),
        Rule(hf + "layer_scale2.lambda1", ours + "ls2.gamma", IDENTITY),
    ]
    for name in ("norm1", "norm2"):
        rules += [Rule(hf + f"{name}.weight", ours + f"{name}.scale"), Rule(hf + f"{name}.bias", ours + f"{name}.bias")]
    linears = [("attention.attention.query", "attn.q_proj"), ("attention.attention.key", "attn.k_proj")]
    linears += [("attention.attention.value", "attn.v_proj"), ("attention.output.dense", "attn.o_proj")]
    linears += [("mlp.fc1", "mlp.fc1"), ("mlp.fc2", "mlp.fc2")]
    for theirs, mine in linears:
        rules += [
            Rule(hf + f"{theirs}.weight", ours + f"{mine}.kernel", TRANSPOSE),
            Rule(hf + f"{theirs}.bias", ours + f"{mine}.bias", IDENTITY),
        ]
    return rules


def timm_position_tables(cls_token, position_embeddings, out_grid: tuple[int, int], *, name: str):
    """HF ``cls_token [1,1,D]`` and ``position_embeddings [1,1+N,D]`` -> timm-layout
    ``(cls_token + row 0, patch rows resampled to out_grid)``, keeping the checkpoint's shapes' rank."""
    if position_embeddings.ndim != 3 or position_embeddings.shape[1] < 2:
        raise ValueError(f"{name}: expected [1, 1 + N, D], got {position_embeddings.shape}")
    patches = position_embeddings[0, 1:]
    folded = cls_token + position_embeddings[:, :1]
    resampled = resample_pos_embed(patches, square_grid(patches.shape[0], name=name), out_grid, name=name)
    return folded, resampled


def _prepare(reader, cfg: ViTConfig, prefix: str):
    cls_name, pos_name = prefix + "embeddings.cls_token", prefix + "embeddings.position_embeddings"
    for name in (cls_name, pos_name):
        if name not in reader:
            raise KeyError(f"{reader.hf_dir}: no tensor {name!r}")
    cls, pos = timm_position_tables(reader.get(cls_name), reader.get(pos_name), cfg.grid, name=pos_name)
    skip = [re.escape(prefix) + r"embeddings\.mask_token", re.escape(prefix) + r"layernorm\..*", r"classifier\..*"]
    return {cls_name: cls, pos_name: pos}, skip + unused_blocks(cfg, prefix + "encoder.layer.{i}")


def import_hf(hf_dir: str | os.PathLike, *, image_size: int | None = None, **overrides) -> tuple[ViTConfig, Any]:
    """``(ViTConfig, nnx.State)`` from an HF DINOv2-with-registers checkpoint; an ``image_size`` whose
    grid differs from the checkpoint's resamples the patch position rows once, here."""
    return import_tower(
        hf_dir, make_config=config_from_hf, prefixes=("dinov2_with_registers.",), prepare=_prepare,
        rules=weight_rules, image_size=image_size, overrides=overrides,
    )


def verify(hf_dir: str | os.PathLike, *, image_size: int | None = None, seed: int = 0, batch: int = 2) -> float:
    """Max |ours - transformers| of the fp32 patch features on random uint8 images.

    With ``image_size`` other than the checkpoint's, ours resamples at import and HF interpolates at
    run time; the two agree because both use bicubic + antialias on the patch rows.
    """
    import torch
    import transformers

    hf_dir = os.fspath(hf_dir)
    cfg, state = import_hf(hf_dir, image_size=image_size)
    tower = transformers.Dinov2WithRegistersModel.from_pretrained(
        hf_dir, dtype=torch.float32, attn_implementation="eager"
    ).eval()
    return ours_vs_hf(cfg, state, tower, random_images(cfg, batch=batch, seed=seed))
