"""Prismatic / MiniVLA training checkpoints and OpenVLA's Hugging Face export -> our VLA, and back to Prismatic.

Two layouts of the same model (DINOv2 + SigLIP timm towers, the fused GELU MLP projector, an HF causal LM):

* **Prismatic** (and MiniVLA, which is Prismatic with Qwen2.5): ``torch.save({"model": {MODULE: state_dict}})`` in
  ``RUN_DIR/checkpoints/*.pt`` beside ``RUN_DIR/config.json`` and, for a VLA run, ``dataset_statistics.json``.
  Modules: ``vision_backbone`` (``dino_featurizer.*``, ``siglip_featurizer.*``), ``projector`` (``projector.0/2/4``)
  and ``llm_backbone`` (``llm.model.*``, ``llm.lm_head.weight``). Only the trained modules are saved: an ``align``
  checkpoint holds the projector alone, ``finetune`` the projector and the LLM; a VLA that trained its towers also
  holds ``vision_backbone``. Missing parts come from HF directories (``dino_dir``, ``siglip_dir``, ``llm_dir``).
* **OpenVLA HF** (``modeling_prismatic.py``): safetensors with ``vision_backbone.featurizer.*`` (DINO),
  ``vision_backbone.fused_featurizer.*`` (SigLIP, LayerScale ``gamma`` renamed ``scale_factor``), ``projector.fc1..3``
  and ``language_model.*``, a ``config.json`` with ``text_config``, ``timm_model_ids`` and ``norm_stats``.

Files are read with ``torch.load(weights_only=True)`` (plain tensors in dicts; pickled code is refused) or
safetensors. Every size comes from the tensors; the attention head counts, which tensors do not hold, come from the
run's ``config.json`` (known backbone ids, an OpenVLA ``text_config``, or the ``motionvla`` entry our export writes)
or from ``heads=``. MiniVLA's action ids (151665..151920, ``<|extra_0..255|>``) are ours, so they stay where they
are; an LLM with fewer embedding rows (a ``-pure`` VLM, 151680) is grown to 151936 with the action rows at the mean.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from motionvla_jax.convert import timm_vit
from motionvla_jax.convert.mapping import (IDENTITY, TRANSPOSE, Rule, export_tensors, fill_state,
                                           flat_params, import_tensors, layer_params, stacked_params)
from motionvla_jax.convert.posemb import PreparedCheckpoint
from motionvla_jax.convert.prismatic_files import (OPENVLA, PRISMATIC, VISION_BACKBONES, DictReader,  # noqa: F401
                                                   Layout, PrismaticFormatError, Source, backbone_ids,
                                                   is_openvla_dir, need_heads, open_checkpoint, resolve_heads)
from motionvla_jax.models.qwen2 import QwenConfig
from motionvla_jax.models.vla import VLAConfig

KIND = "prismatic"
STACKS = ("vision.dino.blocks", "vision.siglip.blocks", "llm.layers")
ACTION_BEGIN, NUM_ACTION_TOKENS, EMBEDDING_ROWS = 151665, 256, 151936  # MiniVLA's <|extra_i|> ids, Qwen's padding

def llm_config_from_tensors(source: Source, heads: int, *, rope_theta: float = 1e6, eps: float = 1e-6) -> QwenConfig:
    """Our Qwen2 config from the LLM's tensors under the layout's prefix (sizes) and ``heads``."""
    p, shape = source.layout.llm, source.reader.shape
    names = source.names
    embed = f"{p}model.embed_tokens.weight"
    if embed not in names:
        raise PrismaticFormatError(f"{source.path}: no LLM tensors ({embed} missing)")
    if f"{p}model.layers.0.self_attn.q_proj.bias" not in names:
        raise PrismaticFormatError(f"{source.path}: the LLM has no q_proj bias: not a Qwen2 backbone (Llama-2 in "
                                   f"OpenVLA 7B); only Qwen2.5 LLMs are supported")
    vocab, hidden = shape(embed)
    layers = len({m.group(1) for n in names if (m := re.match(re.escape(p) + r"model\.layers\.(\d+)\.", n))})
    q_rows = shape(f"{p}model.layers.0.self_attn.q_proj.weight")[0]
    if q_rows % heads:
        raise PrismaticFormatError(f"{source.path}: q_proj has {q_rows} rows, not a multiple of {heads} heads")
    head_dim = q_rows // heads
    kv_rows = shape(f"{p}model.layers.0.self_attn.k_proj.weight")[0]
    text = (source.run_config or {}).get("text_config") or {}
    return QwenConfig(hidden=hidden, layers=layers, heads=heads, kv_heads=kv_rows // head_dim, head_dim=head_dim,
                      mlp=shape(f"{p}model.layers.0.mlp.gate_proj.weight")[0], vocab=vocab,
                      rope_theta=float(text.get("rope_theta", rope_theta)), eps=float(text.get("rms_norm_eps", eps)),
                      tie_embeddings=_tied(source, embed, f"{p}lm_head.weight"))


def _tied(source: Source, embed: str, head: str) -> bool:
    """A tied head: none saved, or (as HF's ``state_dict()`` lists the tied head as its own key) a copy of the
    embedding."""
    if head not in source.names:
        return True
    a, b = source.reader.get(embed), source.reader.get(head)
    return a.shape == b.shape and bool(np.array_equal(a, b))


def projector_rules(layout: Layout) -> list[Rule]:
    rules = []
    for k, name in enumerate(layout.projector):
        rules += [Rule(f"{name}.weight", f"projector.fc{k + 1}.kernel", TRANSPOSE),
                  Rule(f"{name}.bias", f"projector.fc{k + 1}.bias", IDENTITY)]
    return rules


def llm_rules(cfg: QwenConfig, layout: Layout) -> list[Rule]:
    from motionvla_jax.convert.qwen2 import weight_rules

    return [Rule(layout.llm + r.hf, "llm." + r.ours, r.transform) for r in weight_rules(cfg)]


def vla_rules(config: VLAConfig, layout: Layout, parts=("dino", "siglip", "projector", "llm")) -> list[Rule]:
    rules = []
    if "dino" in parts:
        rules += timm_vit.weight_rules(config.dino, layout.dino, "vision.dino.", layer_scale=layout.layer_scale)
    if "siglip" in parts:
        rules += timm_vit.weight_rules(config.siglip, layout.siglip, "vision.siglip.", layer_scale=layout.layer_scale)
    if "projector" in parts:
        rules += projector_rules(layout)
    if "llm" in parts:
        rules += llm_rules(config.llm, layout)
    return rules


@dataclasses.dataclass
class Imported:
    config: VLAConfig
    state: Any  # nnx State of the whole VLA
    statistics: dict  # {dataset: {"action": {...}}} (empty for a VLM)
    layout: str
    notes: list[str]  # one line per thing done beyond a plain mapping (parts from HF dirs, vocabulary growth)


def _abstract(config: VLAConfig):
    from flax import nnx

    from motionvla_jax.models.vla import VLA

    return nnx.state(nnx.eval_shape(lambda: VLA(config, rngs=nnx.Rngs(0))), nnx.Param)


def plan(source: Source, *, heads: Mapping[str, int] | None = None, image_size: int | None = None,
         external: Mapping[str, tuple[Any, Any]] | None = None) -> tuple[VLAConfig, list[str]]:
    """Our ``VLAConfig`` for ``source`` and the parts its tensors hold (``external`` parts: ``(config, state)``)."""
    names, layout, external = source.names, source.layout, dict(external or {})
    resolved = resolve_heads(source, heads)
    parts, configs = [], {}
    depth = (((source.run_config or {}).get("model") or {}).get("motionvla") or {}).get("depth", {}) \
        if isinstance((source.run_config or {}).get("model"), dict) else {}
    for part, prefix in (("dino", layout.dino), ("siglip", layout.siglip)):
        if timm_vit.has_tower(names, prefix):
            configs[part] = timm_vit.config_from_tensors(source.reader.shape, names, prefix, role=part,
                                                         heads=need_heads(resolved, part, source), depth=depth.get(part),
                                                         source=source.path)
            parts.append(part)
        elif part in external:
            configs[part] = external[part][0]
        else:
            raise PrismaticFormatError(f"{source.path}: holds no {part} tower (a Prismatic VLM checkpoint saves only "
                                       f"its trained modules); pass --dino-dir and --siglip-dir (HF directories)")
    if f"{layout.projector[0]}.weight" not in names:
        raise PrismaticFormatError(f"{source.path}: no projector ({layout.projector[0]}.weight missing)")
    parts.append("projector")
    if f"{layout.llm}model.embed_tokens.weight" in names:
        configs["llm"] = llm_config_from_tensors(source, need_heads(resolved, "llm", source))
        parts.append("llm")
    elif "llm" in external:
        configs["llm"] = external["llm"][0]
    else:
        raise PrismaticFormatError(f"{source.path}: holds no LLM (an align-stage checkpoint saves the projector "
                                   f"alone); pass --llm-dir (the HF Qwen2.5 directory it started from)")
    size = image_size or configs["dino"].image_size
    width = source.reader.shape(f"{layout.projector[0]}.weight")[1]
    if width != configs["dino"].width + configs["siglip"].width:
        raise PrismaticFormatError(f"{source.path}: the projector takes {width} features, the towers give "
                                   f"{configs['dino'].width} + {configs['siglip'].width}")
    llm = configs["llm"]
    config = VLAConfig(llm=llm.replace(vocab=max(llm.vocab, EMBEDDING_ROWS)),
                       dino=configs["dino"].replace(image_size=size), siglip=configs["siglip"].replace(image_size=size),
                       action_begin=ACTION_BEGIN, num_action_tokens=NUM_ACTION_TOKENS)
    return config, parts


def map_tensors(source: Source, config: VLAConfig, parts: list[str]) -> dict[str, np.ndarray]:
    """Every tensor of ``parts`` mapped onto our per-layer names, checked (every tensor used or named as skipped,
    every parameter filled once, shapes equal). No stacking: a shape-only check of a full-size model stays small."""
    layout, names = source.layout, source.names
    replaced, skip = {}, [r".*rotary_emb\.inv_freq"]
    for part, prefix in (("dino", layout.dino), ("siglip", layout.siglip)):
        if part in parts:
            replaced.update(timm_vit.split_qkv(source.reader.get, names, prefix, getattr(config, part).blocks_built))
            skip += timm_vit.skipped(getattr(config, part), prefix)
    if "llm" in parts and config.llm.tie_embeddings:
        skip.append(re.escape(layout.llm) + r"lm_head\.weight")  # a tied head is saved as a copy of the embedding
    view = PreparedCheckpoint(source.reader, replaced=replaced, skip=skip)
    wanted = tuple(p.replace("dino", "vision.dino").replace("siglip", "vision.siglip") for p in parts)
    targets = {k: v for k, v in layer_params(flat_params(_abstract(config)), STACKS).items() if k.startswith(wanted)}
    if "llm" in parts:  # the checkpoint's own rows; a smaller vocabulary is grown after the mapping
        import jax

        rows = source.reader.shape(f"{layout.llm}model.embed_tokens.weight")[0]
        for name, shape in (("llm.embed_tokens.embedding", (rows, config.llm.hidden)),
                            ("llm.lm_head.kernel", (config.llm.hidden, rows))):
            if name in targets:
                targets[name] = jax.ShapeDtypeStruct(shape, targets[name].dtype)
    return import_tensors(view, vla_rules(config, layout, parts), targets, source=source.path)


def import_checkpoint(path: str | os.PathLike, *, heads: Mapping[str, int] | None = None, image_size: int | None = None,
                      dino_dir: str | None = None, siglip_dir: str | None = None,
                      llm_dir: str | None = None) -> Imported:
    """``Imported`` (config, nnx State, statistics) from a Prismatic / MiniVLA / OpenVLA-HF checkpoint."""
    from motionvla_jax.convert import dinov2, qwen2, siglip

    source = open_checkpoint(path)
    notes = []
    external: dict[str, tuple[Any, Any]] = {}
    size = image_size or VISION_BACKBONES.get(backbone_ids(source.run_config)[0], {}).get("image_size")
    for part, directory, module in (("dino", dino_dir, dinov2), ("siglip", siglip_dir, siglip)):
        if directory and not timm_vit.has_tower(source.names, getattr(source.layout, part)):
            external[part] = module.import_hf(directory, image_size=size)
            notes.append(f"{part} tower from {directory}")
    if llm_dir and f"{source.layout.llm}model.embed_tokens.weight" not in source.names:
        external["llm"] = qwen2.import_hf(llm_dir)
        notes.append(f"LLM from {llm_dir}")
    try:
        config, parts = plan(source, heads=heads, image_size=image_size, external=external)
        values = map_tensors(source, config, parts)
    finally:
        source.reader.close()
    for part, (_, state) in external.items():
        prefix = "llm." if part == "llm" else f"vision.{part}."
        values.update({prefix + k: v for k, v in layer_params(
            {n: np.asarray(a) for n, a in flat_params(state).items()}, ("layers", "blocks")).items()})
    rows = values["llm.embed_tokens.embedding"].shape[0]
    if rows < config.llm.vocab:
        values, note = _grow_vocab(values, config, rows)
        notes.append(note)
    abstract = _abstract(config)
    state = fill_state(abstract, stacked_params(values, flat_params(abstract), STACKS))
    statistics = {k: v for k, v in (source.statistics or {}).items() if isinstance(v, dict) and "action" in v}
    return Imported(config, state, statistics, source.layout.name, notes)


def _grow_vocab(values: dict, config: VLAConfig, rows: int) -> tuple[dict, str]:
    """Embedding (and untied head) grown to ``config.llm.vocab`` rows through ``qwen2.resize_vocab``."""
    from motionvla_jax.convert.qwen2 import abstract_state, resize_vocab

    small = config.llm.replace(vocab=rows)
    llm = {k[len("llm."):]: v for k, v in values.items() if k.startswith("llm.")}
    state = fill_state(abstract_state(small), stacked_params(llm, flat_params(abstract_state(small)), ("layers",)))
    ids = range(ACTION_BEGIN, ACTION_BEGIN + NUM_ACTION_TOKENS)
    _, state, report = resize_vocab(small, state, rows=config.llm.vocab, init_ids=[i for i in ids if i >= 0])
    grown = layer_params({k: np.asarray(v) for k, v in flat_params(state).items()}, ("layers",))
    out = {k: v for k, v in values.items() if not k.startswith("llm.")}
    out.update({"llm." + k: v for k, v in grown.items()})
    return out, report.summary()


# --- export -------------------------------------------------------------------------------------------------------

def export_prismatic(config: VLAConfig, state: Any, out_dir: str | os.PathLike, *, vision: bool = False,
                     statistics: Mapping[str, Any] | None = None, model_id: str = "motionvla-export") -> list[str]:
    """Write ``RUN_DIR/checkpoints/latest-checkpoint.pt`` (+ ``config.json``, ``dataset_statistics.json``) in
    Prismatic's layout: ``projector`` and ``llm_backbone`` always (what ``PrismaticVLM.from_pretrained`` requires),
    ``vision_backbone`` with ``vision=True``. Our towers hold the blocks up to the feature block only, so an exported
    ``vision_backbone`` lacks the last block and the final norm (which Prismatic's forward never reads); load it with
    ``strict=False`` or over the original towers."""
    import torch

    from motionvla_jax import atomic

    out = Path(out_dir)
    file = out / "checkpoints" / "latest-checkpoint.pt"
    if file.exists():
        raise FileExistsError(f"{file} already exists; choose an empty --out directory")
    parts = ("dino", "siglip", "projector", "llm") if vision else ("projector", "llm")
    values = {k: np.asarray(v) for k, v in flat_params(state).items()}
    wanted = tuple(p.replace("dino", "vision.dino").replace("siglip", "vision.siglip") for p in parts)
    per_layer = {k: v for k, v in layer_params(values, STACKS).items() if k.startswith(wanted)}
    tensors = timm_vit.fuse_qkv(export_tensors(per_layer, vla_rules(config, PRISMATIC, parts), source="VLA state"))
    if config.llm.tie_embeddings:  # HF's state_dict() (what Prismatic saves) lists the tied head as its own key
        tensors[PRISMATIC.llm + "lm_head.weight"] = tensors[PRISMATIC.llm + "model.embed_tokens.weight"]
    model: dict[str, dict] = {}
    for name, array in tensors.items():
        module, _, key = name.partition(".")
        model.setdefault(module, {})[key] = torch.from_numpy(np.ascontiguousarray(array))
    atomic.ensure_dir(file.parent)
    with atomic.atomic_path(str(file), ".pt") as tmp:
        torch.save({"model": model}, str(tmp))
    heads = {"llm": config.llm.heads, "dino": config.dino.heads, "siglip": config.siglip.heads}
    run_config = {"model": {"model_id": model_id, "arch_specifier": "no-align+fused-gelu-mlp",
                            "image_resize_strategy": "resize-naive",
                            "motionvla": {"heads": heads, "depth": {"dino": config.dino.depth,
                                                                    "siglip": config.siglip.depth}}}}
    vision_id = next((k for k, v in VISION_BACKBONES.items() if v["image_size"] == config.dino.image_size
                      and (config.dino.width, config.siglip.width) == (1024, 1152)), None)
    if vision_id:
        run_config["model"]["vision_backbone_id"] = vision_id
    atomic.write_text(str(out / "config.json"), json.dumps(run_config, indent=2))
    written = [str(file.relative_to(out)), "config.json"]
    if statistics:
        atomic.write_text(str(out / "dataset_statistics.json"), json.dumps(dict(statistics), indent=2))
        written.append("dataset_statistics.json")
    return written
