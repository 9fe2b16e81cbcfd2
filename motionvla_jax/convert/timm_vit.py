"""timm ``VisionTransformer`` towers as Prismatic / OpenVLA store them -> our ViT, and back.

timm names (``vit_large_patch14_reg4_dinov2.lvd142m``, ``vit_so400m_patch14_siglip_224``, built at 224 px):
``patch_embed.proj.{weight,bias}`` (a Conv2d), ``pos_embed [1, N, D]`` (patch rows only: DINOv2 is built with
``no_embed_class=True`` and SigLIP has no class token), ``cls_token [1, 1, D]``, ``reg_token [1, R, D]``,
``blocks.{i}.{norm1,norm2}``, ``blocks.{i}.attn.qkv`` (q, k, v fused on the output axis), ``blocks.{i}.attn.proj``,
``blocks.{i}.mlp.{fc1,fc2}``, ``blocks.{i}.ls{1,2}.gamma`` (OpenVLA's HF export renames it ``scale_factor``), and
the parts Prismatic never reads: ``norm``, ``fc_norm``, ``head``, SigLIP's attention pool ``attn_pool`` and the blocks
after the feature block. Our layout is timm's ``no_embed_class`` one, so the only layout change is the fused qkv,
which ``split_qkv`` cuts into three virtual names before the mapping engine runs and ``fuse_qkv`` joins on export.

Every size comes from the tensors (width, patch, grid, depth, MLP, registers, LayerScale); the number of attention
heads is the one thing a ViT's tensors do not say, so the caller passes it.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from typing import Any

import numpy as np

from motionvla_jax.convert.mapping import IDENTITY, TRANSPOSE, MappingError, Rule, reshape_to
from motionvla_jax.convert.posemb import square_grid
from motionvla_jax.convert.siglip import patch_conv
from motionvla_jax.models.vision import IMAGENET_MEAN, IMAGENET_STD, INCEPTION_MEAN, INCEPTION_STD, ViTConfig

_QKV = ("q", "k", "v")
# Parts of a timm tower that Prismatic's featurizer (get_intermediate_layers, second-to-last block, no norm) never reads.
UNUSED = (r"norm\..*", r"fc_norm\..*", r"head\..*", r"attn_pool\..*")


def block_indices(names, prefix: str) -> list[int]:
    pattern = re.compile(re.escape(prefix) + r"blocks\.(\d+)\.")
    return sorted({int(m.group(1)) for n in names if (m := pattern.match(n))})


def has_tower(names, prefix: str) -> bool:
    return f"{prefix}patch_embed.proj.weight" in names


def config_from_tensors(shape_of, names, prefix: str, *, role: str, heads: int, depth: int | None = None,
                        source: str) -> ViTConfig:
    """Our ``ViTConfig`` of the timm tower under ``prefix``; ``role`` "dino" or "siglip" picks the pixel
    normalization (ImageNet / Inception, as timm's default configs). ``depth`` defaults to the blocks present."""
    names = set(names)
    need = [f"{prefix}patch_embed.proj.weight", f"{prefix}pos_embed", f"{prefix}blocks.0.mlp.fc1.weight"]
    missing = [n for n in need if n not in names]
    if missing:
        raise MappingError(f"{source}: the {role} tower lacks {missing}")
    width, channels, patch, _ = shape_of(need[0])
    if channels != 3:
        raise MappingError(f"{source}: {need[0]} has {channels} input channels, expected 3")
    pos = shape_of(need[1])
    side, _ = square_grid(pos[-2], name=f"{source}: {need[1]}")
    present = block_indices(names, prefix)
    if present != list(range(len(present))):
        raise MappingError(f"{source}: the {role} tower's blocks are not numbered 0..n-1: {present[:8]}...")
    registers = shape_of(f"{prefix}reg_token")[1] if f"{prefix}reg_token" in names else 0
    if width % heads:
        raise MappingError(f"{source}: the {role} tower is {width} wide, not a multiple of {heads} heads")
    mean, std = (IMAGENET_MEAN, IMAGENET_STD) if role == "dino" else (INCEPTION_MEAN, INCEPTION_STD)
    return ViTConfig(
        image_size=side * patch, patch_size=patch, width=width, depth=depth or len(present), heads=heads,
        mlp=shape_of(need[2])[0], class_token=f"{prefix}cls_token" in names, registers=registers,
        layer_scale=any(n.startswith(f"{prefix}blocks.0.ls1.") for n in names), pixel_mean=mean, pixel_std=std,
    )


def weight_rules(cfg: ViTConfig, prefix: str, ours: str, *, layer_scale: str = "gamma") -> list[Rule]:
    """timm name (under ``prefix``, with the qkv split into ``attn.q/k/v``) <-> our name (under ``ours``)."""
    timm, mine = prefix + "blocks.{i}.", ours + "blocks.{i}."
    rules = [
        Rule(prefix + "patch_embed.proj.weight", ours + "patch_embed.kernel", patch_conv(cfg)),
        Rule(prefix + "patch_embed.proj.bias", ours + "patch_embed.bias", IDENTITY),
        Rule(prefix + "pos_embed", ours + "pos_embed", reshape_to(lambda s: (1, *s))),
    ]
    if cfg.class_token:
        rules.append(Rule(prefix + "cls_token", ours + "cls_token", reshape_to(lambda s: (1, *s))))
    if cfg.registers:
        rules.append(Rule(prefix + "reg_token", ours + "reg_tokens", reshape_to(lambda s: (1, *s))))
    for norm in ("norm1", "norm2"):
        rules += [Rule(timm + f"{norm}.weight", mine + f"{norm}.scale"), Rule(timm + f"{norm}.bias", mine + f"{norm}.bias")]
    linears = [(f"attn.{x}", f"attn.{x}_proj") for x in _QKV]
    linears += [("attn.proj", "attn.o_proj"), ("mlp.fc1", "mlp.fc1"), ("mlp.fc2", "mlp.fc2")]
    for theirs, own in linears:
        rules += [Rule(timm + f"{theirs}.weight", mine + f"{own}.kernel", TRANSPOSE),
                  Rule(timm + f"{theirs}.bias", mine + f"{own}.bias", IDENTITY)]
    if cfg.layer_scale:
        rules += [Rule(timm + f"ls1.{layer_scale}", mine + "ls1.gamma"), Rule(timm + f"ls2.{layer_scale}", mine + "ls2.gamma")]
    return rules


def skipped(cfg: ViTConfig, prefix: str) -> list[str]:
    """Regexes of the tower's tensors the model has no place for (final norms, pools, blocks after the feature block)."""
    p = re.escape(prefix)
    late = [p + rf"blocks\.{i}\..*" for i in range(cfg.blocks_built, cfg.depth)]
    return [p + u for u in UNUSED] + late + [p + r"blocks\.\d+\.attn\.qkv\.(weight|bias)"]


def split_qkv(get, names, prefix: str, blocks: int) -> dict[str, np.ndarray]:
    """``{prefix}blocks.{i}.attn.{q,k,v}.{weight,bias}`` cut from the fused ``attn.qkv`` tensor of each of the first
    ``blocks`` blocks (views, no copy)."""
    out = {}
    for i in [i for i in block_indices(names, prefix) if i < blocks]:
        for kind in ("weight", "bias"):
            name = f"{prefix}blocks.{i}.attn.qkv.{kind}"
            if name not in names:
                continue
            fused = get(name)
            if fused.shape[0] % 3:
                raise MappingError(f"{name}: {fused.shape[0]} rows do not split into q, k, v")
            third = fused.shape[0] // 3
            for j, x in enumerate(_QKV):
                out[f"{prefix}blocks.{i}.attn.{x}.{kind}"] = fused[j * third:(j + 1) * third]
    return out


def fuse_qkv(tensors: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The inverse of ``split_qkv`` over exported tensors: ``attn.q/k/v`` joined into ``attn.qkv``."""
    out: dict[str, np.ndarray] = {}
    pattern = re.compile(r"^(.*blocks\.\d+\.attn\.)q\.(weight|bias)$")
    for name, value in tensors.items():
        m = pattern.match(name)
        if m:
            base, kind = m.groups()
            out[f"{base}qkv.{kind}"] = np.concatenate([tensors[f"{base}{x}.{kind}"] for x in _QKV], axis=0)
        elif not re.match(r"^.*blocks\.\d+\.attn\.[kv]\.(weight|bias)$", name):
            out[name] = value
    return out


def hf_tower(cfg: ViTConfig, timm_tensors: Mapping[str, Any], *, role: str):
    """A transformers tower (``Dinov2WithRegistersModel`` or ``SiglipVisionModel``, exact GELU, eager attention)
    holding the timm-named weights of ``cfg``'s built blocks: the PyTorch reference that ``verify`` runs.

    DINOv2 in transformers keeps a CLS position row; timm's ``no_embed_class`` layout has none, so the row is zero
    and the class token is timm's (the same function). Only the blocks up to the feature block are built."""
    import torch
    import transformers

    def t(name):
        return torch.from_numpy(np.ascontiguousarray(np.asarray(timm_tensors[name], np.float32)))

    common = dict(hidden_size=cfg.width, num_hidden_layers=cfg.blocks_built, num_attention_heads=cfg.heads,
                  image_size=cfg.image_size, patch_size=cfg.patch_size, hidden_act="gelu", layer_norm_eps=cfg.eps)
    state = {}
    if role == "dino":
        if cfg.mlp % cfg.width:
            raise MappingError(f"reference dino tower: transformers takes an integer MLP ratio, got {cfg.mlp}/{cfg.width}")
        config = transformers.Dinov2WithRegistersConfig(mlp_ratio=cfg.mlp // cfg.width, num_register_tokens=cfg.registers,
                                                        layerscale_value=1.0, **common)
        model = transformers.Dinov2WithRegistersModel(config)
        emb, layer = "embeddings.", "encoder.layer.{i}."
        pos = t("pos_embed")
        state[emb + "position_embeddings"] = torch.cat([torch.zeros_like(pos[:, :1]), pos], dim=1)
        state[emb + "cls_token"] = t("cls_token")
        state[emb + "register_tokens"] = t("reg_token")
        state[emb + "patch_embeddings.projection.weight"] = t("patch_embed.proj.weight")
        state[emb + "patch_embeddings.projection.bias"] = t("patch_embed.proj.bias")
        names = {"q": "attention.q_proj", "k": "attention.k_proj", "v": "attention.v_proj",  # transformers 5 names
                 "proj": "attention.o_proj", "ls1": "layer_scale1.lambda1", "ls2": "layer_scale2.lambda1"}
    else:
        config = transformers.SiglipVisionConfig(intermediate_size=cfg.mlp, **common)
        model = transformers.SiglipVisionModel(config)
        emb, layer = "embeddings.", "encoder.layers.{i}."
        state[emb + "position_embedding.weight"] = t("pos_embed")[0]
        state[emb + "patch_embedding.weight"] = t("patch_embed.proj.weight")
        state[emb + "patch_embedding.bias"] = t("patch_embed.proj.bias")
        names = {"q": "self_attn.q_proj", "k": "self_attn.k_proj", "v": "self_attn.v_proj", "proj": "self_attn.out_proj"}
    norms = {"norm1": "norm1", "norm2": "norm2"} if role == "dino" else {"norm1": "layer_norm1", "norm2": "layer_norm2"}
    for i in range(cfg.blocks_built):
        b, h = f"blocks.{i}.", layer.format(i=i)
        qkv_w, qkv_b = t(b + "attn.qkv.weight"), t(b + "attn.qkv.bias")
        for j, x in enumerate(_QKV):
            state[h + names[x] + ".weight"] = qkv_w.chunk(3)[j]
            state[h + names[x] + ".bias"] = qkv_b.chunk(3)[j]
        for kind in ("weight", "bias"):
            state[h + names["proj"] + f".{kind}"] = t(b + f"attn.proj.{kind}")
            state[h + f"mlp.fc1.{kind}"] = t(b + f"mlp.fc1.{kind}")
            state[h + f"mlp.fc2.{kind}"] = t(b + f"mlp.fc2.{kind}")
            for ours, theirs in norms.items():
                state[h + f"{theirs}.{kind}"] = t(b + f"{ours}.{kind}")
        if role == "dino":
            state[h + names["ls1"]] = t(b + "ls1.gamma")
            state[h + names["ls2"]] = t(b + "ls2.gamma")
    expected = {k for k in model.state_dict() if not k.startswith(("layernorm.", "post_layernorm.", "head."))
                and "mask_token" not in k}
    if set(state) != expected:
        raise MappingError(f"reference {role} tower: built {sorted(set(state) ^ expected)[:6]} differently")
    model.load_state_dict(state, strict=False)
    return model.eval()
