"""Prismatic / MiniVLA / OpenVLA-HF checkpoint files: finding and reading them safely, their layouts, and what
their run configs say (backbone ids, head counts, dataset statistics). ``convert.prismatic`` maps the tensors.

``.pt`` files are read with ``torch.load(weights_only=True)``: plain tensors in dicts load, a file that would run
pickled code is refused in one line. OpenVLA HF directories are safetensors (``SafetensorsReader``).
"""

from __future__ import annotations

import dataclasses
import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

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


def _looks_like_torch_save(file: Path) -> bool:
    """torch.save writes a zip archive (legacy: a pickle, whose first byte is the PROTO opcode 0x80); anything else
    is damaged or another format, which torch would only report as a weights_only refusal."""
    import zipfile

    with open(file, "rb") as f:
        first = f.read(1)
    return first == b"\x80" or zipfile.is_zipfile(file)


def read_prismatic(path: Path) -> tuple[dict[str, np.ndarray], Path]:
    """The flattened ``{MODULE.name: array}`` of a Prismatic ``.pt`` (read with ``weights_only=True``)."""
    import pickle

    import torch

    file, run = find_checkpoint_file(path)
    if not _looks_like_torch_save(file):
        raise PrismaticFormatError(f"{file}: not a torch checkpoint (neither torch.save's zip archive nor a pickle; "
                                   "damaged or another format)")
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


def need_heads(heads, part: str, source: Source) -> int:
    if heads[part] is None:
        raise PrismaticFormatError(f"{source.path}: cannot tell the {part} tower's/LLM's attention heads (tensors do "
                                   f"not hold them and the run config names no known backbone); pass "
                                   f"--heads {part}=N")
    return heads[part]
