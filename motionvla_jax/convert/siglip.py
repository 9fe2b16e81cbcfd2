"""SigLIP vision tower checkpoints (HF ``SiglipVisionModel`` or the vision half of ``SiglipModel``) -> our ViT.

What is imported: patch conv, position table and the blocks up to the feature block. What is skipped on
purpose: later blocks, ``post_layernorm`` and the attention-pool ``head`` (Prismatic reads the
second-to-last block without the final norm), and the text tower of a full ``SiglipModel``.

GELU: published SigLIP configs say ``gelu_pytorch_tanh`` (big_vision trains with the tanh form), but
Prismatic/OpenVLA run these weights through timm with exact erf GELU, and that is what our tower runs.
``verify`` therefore builds its transformers reference with ``hidden_act="gelu"``.

The tower-import plumbing (``import_tower``, ``ours_vs_hf``, patch-conv layout) is shared with
``convert.dinov2``, whose tower is this one plus CLS, registers and LayerScale.
"""

from __future__ import annotations

import os
import re
from typing import Any

import numpy as np

from motionvla_jax.convert.mapping import (
    IDENTITY,
    TRANSPOSE,
    Rule,
    Transform,
    fill_state,
    flat_params,
    import_tensors,
    layer_params,
    stacked_params,
)
from motionvla_jax.convert.posemb import PreparedCheckpoint, resample_pos_embed, square_grid
from motionvla_jax.convert.qwen2 import read_hf_config
from motionvla_jax.convert.safetensors_io import SafetensorsReader
from motionvla_jax.models.vision import INCEPTION_MEAN, INCEPTION_STD, ViTConfig, abstract_vit_state

KIND = "siglip"
VERIFY_TOLERANCE = 1e-4
STACKS = ("blocks",)  # our stacked ViT blocks (both towers): params [layers, ...], rules name one block each
_GELUS = ("gelu", "gelu_pytorch_tanh", "gelu_new", "gelu_fast")  # all read as exact erf GELU here


class UnsupportedSiglipConfigError(ValueError):
    """An HF config that is not a SigLIP vision tower our ViT implements."""


def vision_section(cfg: dict) -> dict | None:
    """The vision tower's config: the dict itself, or ``vision_config`` of a full ``siglip`` config."""
    if cfg.get("model_type") == "siglip_vision_model":
        return cfg
    if cfg.get("model_type") == "siglip" and isinstance(cfg.get("vision_config"), dict):
        return cfg["vision_config"]
    return None


def matches(cfg: dict) -> bool:
    return vision_section(cfg) is not None


def config_from_hf(cfg: dict, *, source: str = "config.json", image_size: int | None = None, **overrides) -> ViTConfig:
    """Our ``ViTConfig`` for the SigLIP tower in ``cfg``; ``image_size`` defaults to the checkpoint's."""
    vision = vision_section(cfg)
    if vision is None:
        raise UnsupportedSiglipConfigError(f"{source}: model_type {cfg.get('model_type')!r} is not a SigLIP vision tower")
    act = vision.get("hidden_act", "gelu_pytorch_tanh")
    if act not in _GELUS:
        raise UnsupportedSiglipConfigError(f"{source}: hidden_act {act!r} is not a GELU")
    if int(vision.get("num_channels", 3)) != 3:
        raise UnsupportedSiglipConfigError(f"{source}: num_channels {vision.get('num_channels')} is not 3")
    try:
        return ViTConfig(
            image_size=int(image_size or vision.get("image_size", 224)),
            patch_size=int(vision.get("patch_size", 16)),
            width=int(vision["hidden_size"]),
            depth=int(vision["num_hidden_layers"]),
            heads=int(vision["num_attention_heads"]),
            mlp=int(vision["intermediate_size"]),
            class_token=False,
            registers=0,
            layer_scale=False,
            pixel_mean=INCEPTION_MEAN,
            pixel_std=INCEPTION_STD,
            eps=float(vision.get("layer_norm_eps", 1e-6)),
            **overrides,
        )
    except KeyError as err:
        raise UnsupportedSiglipConfigError(f"{source}: missing field {err.args[0]!r}") from None


def patch_conv(cfg: ViTConfig) -> Transform:
    """torch Conv2d weight ``[D, 3, p, p]`` <-> our patch kernel ``[p*p*3, D]`` (pixels row, col, channel)."""
    p = cfg.patch_size
    return Transform(
        "patch-conv",
        lambda a, shape: a.transpose(2, 3, 1, 0).reshape(shape),
        lambda a: a.reshape(p, p, 3, -1).transpose(3, 2, 0, 1),
    )


def checkpoint_prefix(names: list[str], candidates: tuple[str, ...]) -> str:
    """The first of ``candidates`` under which the checkpoint's tower lives ("" = at the top)."""
    for prefix in candidates:
        if any(n.startswith(prefix + "embeddings.") for n in names):
            return prefix
    return ""


def unused_blocks(cfg: ViTConfig, layer_template: str) -> list[str]:
    """Regexes for the blocks after the feature block, ``layer_template`` naming a block with ``{i}``."""
    return [layer_template.format(i=i).replace(".", r"\.") + r"\..*" for i in range(cfg.blocks_built, cfg.depth)]


def weight_rules(cfg: ViTConfig, prefix: str = "") -> list[Rule]:
    hf, ours = prefix + "encoder.layers.{i}.", "blocks.{i}."
    rules = [
        Rule(prefix + "embeddings.patch_embedding.weight", "patch_embed.kernel", patch_conv(cfg)),
        Rule(prefix + "embeddings.patch_embedding.bias", "patch_embed.bias", IDENTITY),
        Rule(prefix + "embeddings.position_embedding.weight", "pos_embed", IDENTITY),
    ]
    for theirs, mine in (("layer_norm1", "norm1"), ("layer_norm2", "norm2")):
        rules += [Rule(hf + f"{theirs}.weight", ours + f"{mine}.scale"), Rule(hf + f"{theirs}.bias", ours + f"{mine}.bias")]
    linears = [(f"self_attn.{n}_proj", f"attn.{n}_proj") for n in "qkv"]
    linears += [("self_attn.out_proj", "attn.o_proj"), ("mlp.fc1", "mlp.fc1"), ("mlp.fc2", "mlp.fc2")]
    for theirs, mine in linears:
        rules += [
            Rule(hf + f"{theirs}.weight", ours + f"{mine}.kernel", TRANSPOSE),
            Rule(hf + f"{theirs}.bias", ours + f"{mine}.bias", IDENTITY),
        ]
    return rules


def import_tower(hf_dir, *, make_config, prefixes, prepare, rules, image_size, overrides) -> tuple[ViTConfig, Any]:
    """The import both towers share: config, abstract state, then the mapping engine over the checkpoint
    with ``prepare(reader, cfg, prefix) -> (replaced tensors, skip regexes)`` applied first."""
    hf_dir = os.fspath(hf_dir)
    source = os.path.join(hf_dir, "config.json")
    cfg = make_config(read_hf_config(hf_dir), source=source, image_size=image_size, **overrides)
    abstract = abstract_vit_state(cfg)
    with SafetensorsReader(hf_dir) as reader:
        prefix = checkpoint_prefix(reader.keys(), prefixes)
        replaced, skip = prepare(reader, cfg, prefix)
        view = PreparedCheckpoint(reader, replaced=replaced, skip=skip)
        targets = flat_params(abstract)
        values = import_tensors(view, rules(cfg, prefix), layer_params(targets, STACKS), source=hf_dir)
    return cfg, fill_state(abstract, stacked_params(values, targets, STACKS))


def _prepare(reader, cfg: ViTConfig, prefix: str):
    pos_name = prefix + "embeddings.position_embedding.weight"
    if pos_name not in reader:
        raise KeyError(f"{reader.hf_dir}: no position table {pos_name!r}")
    table = reader.get(pos_name)
    pos = resample_pos_embed(table, square_grid(table.shape[0], name=pos_name), cfg.grid, name=pos_name)
    skip = [r"text_model\..*", r"logit_(scale|bias)", re.escape(prefix) + r"(post_layernorm|head)\..*"]
    return {pos_name: pos}, skip + unused_blocks(cfg, prefix + "encoder.layers.{i}")


def import_hf(hf_dir: str | os.PathLike, *, image_size: int | None = None, **overrides) -> tuple[ViTConfig, Any]:
    """``(ViTConfig, nnx.State)`` from an HF SigLIP checkpoint; ``image_size`` other than the
    checkpoint's resamples the position table once, here (bicubic, antialias, as timm)."""
    return import_tower(
        hf_dir, make_config=config_from_hf, prefixes=("vision_model.",), prepare=_prepare, rules=weight_rules,
        image_size=image_size, overrides=overrides,
    )


def random_images(cfg: ViTConfig, *, batch: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, size=(batch, cfg.image_size, cfg.image_size, 3), dtype=np.uint8)


def hf_pixel_values(images: np.ndarray, mean, std):
    """The processor math on uint8 images (already at size), as a torch ``[B, 3, H, W]`` float32 tensor."""
    import torch

    x = (images.astype(np.float64) / 255.0 - np.asarray(mean)) / np.asarray(std)
    return torch.from_numpy(x.astype(np.float32).transpose(0, 3, 1, 2).copy())


def ours_vs_hf(cfg: ViTConfig, state: Any, torch_tower, images: np.ndarray, **forward_kwargs) -> float:
    """Max |features(ours) - HF hidden_states[feature block + 1] minus prefix| on ``images``.

    ``hidden_states[0]`` is the embedding output and ``hidden_states[k]`` the output of block k - 1
    (before any final norm), so the second-to-last block is ``hidden_states[-2]``.
    """
    import torch
    from flax import nnx

    from motionvla_jax.models.vision import vit_from_state

    ours = np.asarray(nnx.jit(lambda tower, x: tower(x))(vit_from_state(cfg, state), images))
    with torch.no_grad():
        out = torch_tower(hf_pixel_values(images, cfg.pixel_mean, cfg.pixel_std), output_hidden_states=True, **forward_kwargs)
    theirs = out.hidden_states[cfg.blocks_built][:, cfg.num_prefix :].float().numpy()
    return float(np.max(np.abs(ours - theirs)))


def verify(hf_dir: str | os.PathLike, *, seed: int = 0, batch: int = 2) -> float:
    """Max |ours - transformers| of the fp32 patch features on random uint8 images at the checkpoint size."""
    import torch
    import transformers

    hf_dir = os.fspath(hf_dir)
    cfg, state = import_hf(hf_dir)
    hf_cfg = transformers.AutoConfig.from_pretrained(hf_dir)
    if hf_cfg.model_type == "siglip":
        hf_cfg.vision_config.hidden_act = "gelu"
        tower = transformers.SiglipModel.from_pretrained(
            hf_dir, config=hf_cfg, dtype=torch.float32, attn_implementation="eager"
        ).vision_model
    else:
        hf_cfg.hidden_act = "gelu"
        tower = transformers.SiglipVisionModel.from_pretrained(
            hf_dir, config=hf_cfg, dtype=torch.float32, attn_implementation="eager"
        )
    return ours_vs_hf(cfg, state, tower.eval(), random_images(cfg, batch=batch, seed=seed))
