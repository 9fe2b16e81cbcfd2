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
from motionvla_jax.convert.mapping import (IDENTITY, TRANSPOSE, MappingError, Rule, export_tensors, fill_state,
                                           flat_params, import_tensors, layer_params, stacked_params)
from motionvla_jax.convert.posemb import PreparedCheckpoint
from motionvla_jax.models.qwen2 import QwenConfig
from motionvla_jax.models.vision import ViTConfig
from motionvla_jax.models.vla import VLAConfig

KIND = "prismatic"
VERIFY_TOLERANCE = 1e-4
STACKS = ("vision.dino.blocks", "vision.siglip.blocks", "llm.layers")
ACTION_BEGIN, NUM_ACTION_TOKENS, EMBEDDING_ROWS = 151665, 256, 151936  # MiniVLA's <|extra_i|> ids, Qwen's padding

# Head counts of the published backbones (the one size their tensors do not hold). Qwen2.5 ids as Prismatic /
# MiniVLA name them (prismatic/models/backbones/llm/qwen25.py), timm ids as OpenVLA's config.json lists them.
VISION_BACKBONES = {"dinosiglip-vit-so-224px": {"dino": 16, "siglip": 16, "image_size": 224}}
TIMM_HEADS = {"vit_large_patch14_reg4_dinov2.lvd142m": 16, "vit_so400m_patch14_siglip_224": 16}
LLM_HEADS = {"qwen25-0_5b": 14, "qwen25-1_5b": 12, "qwen25-3b": 16, "qwen25-7b": 28}
BASE_VLMS = {  # a VLA run's config names its base VLM; the VLM id names the backbones
    "prism-qwen25-extra-dinosiglip-224px+0_5b": ("dinosiglip-vit-so-224px", "qwen25-0_5b-extra"),
    "prism-qwen25-dinosiglip-224px+0_5b": ("dinosiglip-vit-so-224px", "qwen25-0_5b-pure"),
}


class PrismaticFormatError(ValueError):
    """A checkpoint that is not a Prismatic / OpenVLA one, or one we cannot map; the message names the file."""


@dataclasses.dataclass(frozen=True)
class Layout:
    name: str
    dino: str  # prefix of the DINOv2 tower's timm names
    siglip: str
    layer_scale: str  # the LayerScale parameter's name
    projector: tuple[str, str, str]  # the three Linear layers
    llm: str  # prefix of the HF causal LM's names


PRISMATIC = Layout("prismatic", "vision_backbone.dino_featurizer.", "vision_backbone.siglip_featurizer.", "gamma",
                   ("projector.projector.0", "projector.projector.2", "projector.projector.4"), "llm_backbone.llm.")
OPENVLA = Layout("openvla", "vision_backbone.featurizer.", "vision_backbone.fused_featurizer.", "scale_factor",
                 ("projector.fc1", "projector.fc2", "projector.fc3"), "language_model.")
MODULES = ("vision_backbone", "projector", "llm_backbone")  # Prismatic's checkpoint["model"] keys


class DictReader:
    """Name -> numpy array over an in-memory dict (what ``torch.load`` returns), the mapping engine's reader shape."""

    def __init__(self, tensors: Mapping[str, np.ndarray], source: str):
        self.tensors, self.hf_dir = dict(tensors), source

    def keys(self) -> list[str]:
        return sorted(self.tensors)

    def __contains__(self, name: str) -> bool:
        return name in self.tensors

    def get(self, name: str) -> np.ndarray:
        return self.tensors[name]

    def shape(self, name: str) -> tuple[int, ...]:
        return tuple(self.tensors[name].shape)

    def close(self) -> None:
        pass


@dataclasses.dataclass
class Source:
    """An opened checkpoint: its layout, a tensor reader, and what its run directory says."""

    path: str
    layout: Layout
    reader: Any  # DictReader or SafetensorsReader
    run_config: dict | None
    statistics: dict | None  # dataset_statistics.json / OpenVLA norm_stats

    @property
    def names(self) -> set[str]:
        return set(self.reader.keys())


def _to_numpy(value, where: str) -> np.ndarray:
    import torch

    if not isinstance(value, torch.Tensor):
        raise PrismaticFormatError(f"{where}: expected a tensor, got {type(value).__name__}")
    value = value.detach().cpu()
    return (value.float() if value.is_floating_point() else value).numpy()


def find_checkpoint_file(path: Path) -> tuple[Path, Path]:
    """``(the .pt file, the run directory)`` of a Prismatic run directory, its ``checkpoints/`` or one file:
    ``latest-checkpoint.pt`` if present, else the ``step-*.pt`` with the largest step."""
    if path.is_file():
        run = path.parent.parent if path.parent.name == "checkpoints" else path.parent
        return path, run
    run = path.parent if path.name == "checkpoints" else path
    directory = run / "checkpoints"
    if not directory.is_dir():
        raise PrismaticFormatError(f"{path}: no checkpoints/ directory and not a .pt file (a Prismatic run directory "
                                   f"holds checkpoints/*.pt beside config.json)")
    if (directory / "latest-checkpoint.pt").is_file():
        return directory / "latest-checkpoint.pt", run
    steps = sorted(directory.glob("step-*.pt"), key=lambda p: int(re.search(r"step-(\d+)", p.name).group(1))
                   if re.search(r"step-(\d+)", p.name) else -1)
    if not steps:
        raise PrismaticFormatError(f"{directory}: no latest-checkpoint.pt and no step-*.pt")
    return steps[-1], run


def read_prismatic(path: Path) -> tuple[dict[str, np.ndarray], Path]:
    """The flattened ``{MODULE.name: array}`` of a Prismatic ``.pt`` (read with ``weights_only=True``)."""
    import pickle

    import torch

    file, run = find_checkpoint_file(path)
    try:
        blob = torch.load(file, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        first = str(err).strip().splitlines()[0][:200] if str(err).strip() else ""
        raise PrismaticFormatError(f"{file}: refused: not loadable with weights_only=True (the file holds more than "
                                   f"tensors in dicts; {first})") from None
    except (RuntimeError, EOFError, OSError) as err:
        raise PrismaticFormatError(f"{file}: not a readable torch checkpoint ({type(err).__name__}: "
                                   f"{str(err).splitlines()[0][:200] if str(err) else ''})") from None
    model = blob.get("model") if isinstance(blob, dict) else None
    if not isinstance(model, dict):
        raise PrismaticFormatError(f"{file}: expected {{'model': {{module: state_dict}}}}, got "
                                   f"{sorted(blob)[:5] if isinstance(blob, dict) else type(blob).__name__}")
    unknown = sorted(set(model) - set(MODULES))
    if unknown:
        raise PrismaticFormatError(f"{file}: unknown module(s) {unknown} under 'model' (expected some of {MODULES})")
    flat = {}
    for module, state in model.items():
        if not isinstance(state, dict):
            raise PrismaticFormatError(f"{file}: model[{module!r}] is a {type(state).__name__}, not a state dict")
        for name, value in state.items():
            flat[f"{module}.{name}"] = _to_numpy(value, f"{file}: model[{module!r}][{name!r}]")
    return flat, file


def _read_json(path: Path) -> dict | None:
    if not path.is_file():
        return None
    from motionvla_jax.atomic import read_json

    return read_json(str(path), error=PrismaticFormatError)


def is_openvla_dir(path: Path) -> bool:
    cfg = _read_json(path / "config.json") if path.is_dir() else None
    return bool(cfg) and (cfg.get("model_type") == "openvla"
                          or "OpenVLAForActionPrediction" in (cfg.get("architectures") or []))


def open_checkpoint(path: str | os.PathLike) -> Source:
    """A Prismatic run / ``.pt`` file or an OpenVLA HF directory, told apart by the files themselves."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such checkpoint")
    if is_openvla_dir(path):
        from motionvla_jax.convert.safetensors_io import SafetensorsReader

        cfg = _read_json(path / "config.json")
        return Source(str(path), OPENVLA, SafetensorsReader(path), cfg, cfg.get("norm_stats"))
    tensors, file = read_prismatic(path)
    _, run = find_checkpoint_file(path)
    return Source(str(file), PRISMATIC, DictReader(tensors, str(file)), _read_json(run / "config.json"),
                  _read_json(run / "dataset_statistics.json"))


def backbone_ids(run_config: dict | None) -> tuple[str | None, str | None]:
    """``(vision_backbone_id, llm_backbone_id)`` from a Prismatic VLM / VLA run config or an OpenVLA config."""
    if not run_config:
        return None, None
    if "vision_backbone_id" in run_config:  # OpenVLA HF config.json
        return run_config.get("vision_backbone_id"), run_config.get("llm_backbone_id")
    model = run_config.get("model") if isinstance(run_config.get("model"), dict) else {}
    if model.get("vision_backbone_id") or model.get("llm_backbone_id"):
        return model.get("vision_backbone_id"), model.get("llm_backbone_id")
    vla = run_config.get("vla") if isinstance(run_config.get("vla"), dict) else {}
    return BASE_VLMS.get(vla.get("base_vlm"), (None, None))


def resolve_heads(source: Source, given: Mapping[str, int] | None) -> dict[str, int | None]:
    """Attention heads of ``llm``, ``dino`` and ``siglip``: ``given`` first, then the run config."""
    heads: dict[str, int | None] = {"llm": None, "dino": None, "siglip": None}
    cfg = source.run_config or {}
    ours = ((cfg.get("model") or {}).get("motionvla") or {}).get("heads") if isinstance(cfg.get("model"), dict) else None
    heads.update({k: int(v) for k, v in (ours or {}).items() if k in heads})
    vision_id, llm_id = backbone_ids(cfg)
    for part in ("dino", "siglip"):
        if heads[part] is None and vision_id in VISION_BACKBONES:
            heads[part] = VISION_BACKBONES[vision_id][part]
    timm_ids = cfg.get("timm_model_ids") or []
    for part, timm_id in zip(("dino", "siglip"), timm_ids):
        if heads[part] is None and timm_id in TIMM_HEADS:
            heads[part] = TIMM_HEADS[timm_id]
    text = cfg.get("text_config") or {}
    if heads["llm"] is None and text.get("num_attention_heads"):
        heads["llm"] = int(text["num_attention_heads"])
    if heads["llm"] is None and llm_id:
        if str(llm_id).startswith(("llama", "mistral", "phi", "vicuna")):
            raise PrismaticFormatError(f"{source.path}: llm_backbone_id {llm_id!r} is not a Qwen2.5 backbone; only "
                                       f"Qwen2.5 LLMs (MiniVLA's) are supported")
        heads["llm"] = next((n for prefix, n in LLM_HEADS.items() if str(llm_id).startswith(prefix + "-")), None)
    heads.update({k: int(v) for k, v in (given or {}).items() if v is not None})
    return heads


def _need(heads, part: str, source: Source) -> int:
    if heads[part] is None:
        raise PrismaticFormatError(f"{source.path}: cannot tell the {part} tower's/LLM's attention heads (tensors do "
                                   f"not hold them and the run config names no known backbone); pass "
                                   f"--heads {part}=N")
    return heads[part]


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
                                                         heads=_need(resolved, part, source), depth=depth.get(part),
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
        configs["llm"] = llm_config_from_tensors(source, _need(resolved, "llm", source))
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


# --- verify -------------------------------------------------------------------------------------------------------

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
