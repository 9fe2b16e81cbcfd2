"""``convert verify`` of a Prismatic / MiniVLA / OpenVLA checkpoint: our forward pass against PyTorch on the
checkpoint's own tensors.

The reference: transformers' ``Dinov2WithRegistersModel`` / ``SiglipVisionModel`` (exact GELU) holding the timm
weights (``timm_vit.hf_tower``; timm itself does not import beside this torch wheel), the projector as Prismatic's
``nn.Sequential``, transformers ``Qwen2ForCausalLM`` over ``[token 0] + patches + tokens[1:]``. Compared: both
towers' patch features (the feature block), the projector output and the logits.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import numpy as np

from motionvla_jax.convert import timm_vit
from motionvla_jax.convert.mapping import MappingError
from motionvla_jax.convert.prismatic import (ACTION_BEGIN, Imported, PrismaticFormatError, Source, import_checkpoint,
                                             open_checkpoint)

VERIFY_TOLERANCE = 1e-4


def reference_logits(imported: Imported, source: Source, images: np.ndarray, tokens: np.ndarray) -> dict[str, Any]:
    """PyTorch reference of the checkpoint's own tensors: transformers towers (exact GELU, timm's weights), a
    ``torch.nn.Sequential`` projector as Prismatic builds it, transformers Qwen2 over ``[token 0] + patches +
    tokens[1:]``. Returns the patch features of both towers, the projector output and the logits."""
    import torch
    import transformers

    from motionvla_jax.convert.qwen2 import config_to_hf
    from motionvla_jax.convert.siglip import hf_pixel_values

    cfg, layout, get = imported.config, source.layout, source.reader.get
    out = {}
    with torch.no_grad():
        feats = []
        for part, prefix in (("dino", layout.dino), ("siglip", layout.siglip)):
            tower_cfg = getattr(cfg, part)
            names = {n[len(prefix):]: get(n) for n in source.names if n.startswith(prefix)}
            names = {k.replace(f".{layout.layer_scale}", ".gamma") if ".ls" in k else k: v for k, v in names.items()}
            tower = timm_vit.hf_tower(tower_cfg, names, role=part)
            hidden = tower(hf_pixel_values(images, tower_cfg.pixel_mean, tower_cfg.pixel_std),
                           output_hidden_states=True).hidden_states[tower_cfg.blocks_built]
            feats.append(hidden[:, tower_cfg.num_prefix:])
            out[part] = feats[-1].numpy()
        proj = torch.nn.Sequential(*[m for k in range(3) for m in (
            [torch.nn.Linear(1, 1)] + ([torch.nn.GELU()] if k < 2 else []))])
        for k, layer in enumerate(layout.projector):
            linear = proj[2 * k]
            w = torch.from_numpy(np.ascontiguousarray(get(f"{layer}.weight")))
            linear.weight = torch.nn.Parameter(w)
            linear.bias = torch.nn.Parameter(torch.from_numpy(np.ascontiguousarray(get(f"{layer}.bias"))))
        patches = proj(torch.cat(feats, dim=-1))
        out["projector"] = patches.numpy()
        llm_cfg = cfg.llm.replace(vocab=source.reader.shape(f"{layout.llm}model.embed_tokens.weight")[0])
        hf_cfg = transformers.Qwen2Config(**{k: v for k, v in config_to_hf(llm_cfg).items()
                                             if k not in ("architectures", "model_type", "dtype")})
        lm = transformers.Qwen2ForCausalLM(hf_cfg).eval()
        lm_state = {n[len(layout.llm):]: torch.from_numpy(np.ascontiguousarray(get(n)))
                    for n in source.names if n.startswith(layout.llm)}
        missing, unexpected = lm.load_state_dict(lm_state, strict=False)
        if [m for m in missing if m != "lm_head.weight"] or unexpected:
            raise MappingError(f"reference LLM: missing {missing[:4]}, unexpected {unexpected[:4]}")
        embeds = lm.get_input_embeddings()(torch.from_numpy(tokens.astype(np.int64)))
        joint = torch.cat([embeds[:, :1], patches, embeds[:, 1:]], dim=1)
        out["logits"] = lm(inputs_embeds=joint).logits.float().numpy()
    return out


def ours(imported: Imported, images: np.ndarray, tokens: np.ndarray) -> dict[str, np.ndarray]:
    """Our patch features, projector output and logits (first ``vocab rows of the checkpoint`` compared) on the
    same inputs."""
    import jax.numpy as jnp
    from flax import nnx

    from motionvla_jax.models.vla import VLA

    model = nnx.eval_shape(lambda: VLA(imported.config, rngs=nnx.Rngs(0)))
    nnx.update(model, imported.state)

    @nnx.jit
    def forward(model, images, tokens):
        dino, siglip = model.vision.dino(images), model.vision.siglip(images)
        lengths = jnp.full((tokens.shape[0],), tokens.shape[1], jnp.int32)
        return dino, siglip, model.embed_images(images), model(images, tokens, lengths)

    dino, siglip, projected, logits = forward(model, jnp.asarray(images), jnp.asarray(tokens, jnp.int32))
    return {"dino": np.asarray(dino), "siglip": np.asarray(siglip), "projector": np.asarray(projected),
            "logits": np.asarray(logits)}


def compared_columns(rows: int, vocab: int) -> int:
    """Logit columns that must agree: all, or for a grown vocabulary the ids below the action ids (rows
    ``ACTION_BEGIN..`` of a smaller table were padding, re-initialised to the mean on import)."""
    return rows if rows >= vocab else min(rows, ACTION_BEGIN)


def compare(a: Mapping[str, np.ndarray], b: Mapping[str, np.ndarray], *, columns: int | None = None) -> dict[str, float]:
    """Max |a - b| per output; logits over the first ``columns`` vocabulary ids (default: those both have)."""
    diffs = {}
    for name in ("dino", "siglip", "projector", "logits"):
        x, y = a[name], b[name]
        if name == "logits":
            n = columns or min(x.shape[-1], y.shape[-1])
            x, y = x[..., :n], y[..., :n]
        diffs[name] = float(np.max(np.abs(x - y)))
    return diffs


def verify(path: str | os.PathLike, *, seed: int = 0, heads: Mapping[str, int] | None = None,
           batch: int = 2, length: int = 6) -> dict[str, float]:
    """Max |ours - PyTorch| of both towers' patch features, the projector and the logits, fp32, on random uint8
    images and tokens. Needs a checkpoint that holds all of its parts (towers included)."""
    imported = import_checkpoint(path, heads=heads)
    source = open_checkpoint(path)
    try:
        for part in ("dino", "siglip"):
            if not timm_vit.has_tower(source.names, getattr(source.layout, part)):
                raise PrismaticFormatError(f"{path}: verify needs the towers in the checkpoint; this one has no "
                                           f"{part} tower (verify the HF tower directories with `convert verify DIR`)")
        rng = np.random.default_rng(seed)
        size = imported.config.dino.image_size
        images = rng.integers(0, 256, (batch, size, size, 3), dtype=np.uint8)
        rows = source.reader.shape(f"{source.layout.llm}model.embed_tokens.weight")[0]
        tokens = rng.integers(0, rows, (batch, length), dtype=np.int32)
        return compare(ours(imported, images, tokens), reference_logits(imported, source, images, tokens),
                       columns=compared_columns(rows, imported.config.llm.vocab))
    finally:
        source.reader.close()
