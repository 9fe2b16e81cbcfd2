"""Qwen2.5 (``Qwen2ForCausalLM``) checkpoints: HF safetensors <-> our NNX ``Qwen2``.

Also the vocabulary resize that makes room for the action tokens: rows are added (or reused inside
the padded embedding) and initialised from the mean of the rows that stay.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
from collections.abc import Sequence
from typing import Any

import numpy as np

from motionvla_jax.convert.mapping import (
    IDENTITY,
    TRANSPOSE,
    Rule,
    export_tensors,
    fill_state,
    flat_params,
    import_tensors,
    layer_params,
    stacked_params,
)
from motionvla_jax.convert.safetensors_io import SafetensorsReader, write_safetensors
from motionvla_jax.models.qwen2 import QwenConfig

KIND = "qwen2"
VERIFY_TOLERANCE = 1e-4
STACKS = ("layers",)  # our stacked decoder layers: params [layers, ...], rules name one layer each


class UnsupportedConfigError(ValueError):
    """An HF config describing a model our Qwen2 does not implement."""


def matches(cfg: dict) -> bool:
    return cfg.get("model_type") == "qwen2" or "Qwen2ForCausalLM" in (cfg.get("architectures") or [])


def _rope_theta(cfg: dict) -> float:
    params = cfg.get("rope_parameters") or {}
    return float(params.get("rope_theta", cfg.get("rope_theta", 1e6)))


def config_from_hf(cfg: dict, *, source: str = "config.json") -> QwenConfig:
    """Our config from an HF Qwen2 ``config.json`` dict; refuses features we do not implement."""
    if not matches(cfg):
        raise UnsupportedConfigError(f"{source}: model_type {cfg.get('model_type')!r} is not qwen2")
    if cfg.get("use_sliding_window"):
        raise UnsupportedConfigError(f"{source}: use_sliding_window=true is not supported")
    if cfg.get("hidden_act", "silu") != "silu":
        raise UnsupportedConfigError(f"{source}: hidden_act {cfg.get('hidden_act')!r} is not silu")
    rope = cfg.get("rope_parameters") or cfg.get("rope_scaling") or {}
    if rope.get("rope_type", rope.get("type", "default")) != "default":
        raise UnsupportedConfigError(f"{source}: rope type {rope.get('rope_type', rope.get('type'))!r} is not default")
    try:
        heads = int(cfg["num_attention_heads"])
        hidden = int(cfg["hidden_size"])
        return QwenConfig(
            hidden=hidden,
            layers=int(cfg["num_hidden_layers"]),
            heads=heads,
            kv_heads=int(cfg.get("num_key_value_heads") or heads),
            head_dim=int(cfg.get("head_dim") or hidden // heads),
            mlp=int(cfg["intermediate_size"]),
            vocab=int(cfg["vocab_size"]),
            rope_theta=_rope_theta(cfg),
            eps=float(cfg.get("rms_norm_eps", 1e-6)),
            tie_embeddings=bool(cfg.get("tie_word_embeddings", False)),
        )
    except KeyError as err:
        raise UnsupportedConfigError(f"{source}: missing field {err.args[0]!r}") from None
    except ValueError as err:
        raise UnsupportedConfigError(f"{source}: {err}") from None


def config_to_hf(cfg: QwenConfig) -> dict:
    """The ``config.json`` dict transformers needs to build ``Qwen2ForCausalLM`` for ``cfg``."""
    return {
        "architectures": ["Qwen2ForCausalLM"],
        "model_type": "qwen2",
        "hidden_size": cfg.hidden,
        "intermediate_size": cfg.mlp,
        "num_hidden_layers": cfg.layers,
        "num_attention_heads": cfg.heads,
        "num_key_value_heads": cfg.kv_heads,
        "head_dim": cfg.head_dim,
        "vocab_size": cfg.vocab,
        "rms_norm_eps": cfg.eps,
        "rope_parameters": {"rope_theta": cfg.rope_theta, "rope_type": "default"},
        "tie_word_embeddings": cfg.tie_embeddings,
        "hidden_act": "silu",
        "max_position_embeddings": 32768,
        "use_sliding_window": False,
        "attention_dropout": 0.0,
        "dtype": cfg.param_dtype,
    }


def read_hf_config(hf_dir: str | os.PathLike) -> dict:
    """An HF ``config.json`` (every kind's), NaN and infinite numbers refused (``read_finite_json``)."""
    from motionvla_jax.convert import read_finite_json

    path = os.path.join(os.fspath(hf_dir), "config.json")
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path} not found")
    return read_finite_json(path)


def weight_rules(cfg: QwenConfig) -> list[Rule]:
    """HF name <-> our dotted name, for every tensor of ``Qwen2ForCausalLM``.

    Layer rules name one layer (``layers.{i}....``); see ``mapping.layer_params`` for the stacked arrays."""
    layer = "model.layers.{i}."
    ours = "layers.{i}."
    rules = [
        Rule("model.embed_tokens.weight", "embed_tokens.embedding", IDENTITY),
        Rule("model.norm.weight", "final_norm.scale", IDENTITY),
        Rule(layer + "input_layernorm.weight", ours + "attn_norm.scale", IDENTITY),
        Rule(layer + "post_attention_layernorm.weight", ours + "mlp_norm.scale", IDENTITY),
        Rule(layer + "self_attn.o_proj.weight", ours + "attn.o_proj.kernel", TRANSPOSE),
    ]
    for proj in ("q_proj", "k_proj", "v_proj"):
        rules.append(Rule(layer + f"self_attn.{proj}.weight", ours + f"attn.{proj}.kernel", TRANSPOSE))
        rules.append(Rule(layer + f"self_attn.{proj}.bias", ours + f"attn.{proj}.bias", IDENTITY))
    for proj in ("gate_proj", "up_proj", "down_proj"):
        rules.append(Rule(layer + f"mlp.{proj}.weight", ours + f"mlp.{proj}.kernel", TRANSPOSE))
    if not cfg.tie_embeddings:
        rules.append(Rule("lm_head.weight", "lm_head.kernel", TRANSPOSE))
    return rules


def abstract_state(cfg: QwenConfig) -> Any:
    """The model's parameter state as shapes and dtypes only."""
    from flax import nnx

    from motionvla_jax.models.qwen2 import Qwen2

    return nnx.state(nnx.eval_shape(lambda: Qwen2(cfg, rngs=nnx.Rngs(0))), nnx.Param)


def build_model(cfg: QwenConfig, state: Any):
    """A ``Qwen2`` holding ``state`` (no random init of its own)."""
    from flax import nnx

    from motionvla_jax.models.qwen2 import Qwen2

    model = nnx.eval_shape(lambda: Qwen2(cfg, rngs=nnx.Rngs(0)))
    nnx.update(model, state)
    return model


def import_hf(hf_dir: str | os.PathLike, *, dtype: str = "float32", param_dtype: str = "float32"):
    """``(QwenConfig, nnx.State)`` from an HF Qwen2 checkpoint directory (single or sharded safetensors)."""
    hf_dir = os.fspath(hf_dir)
    cfg = config_from_hf(read_hf_config(hf_dir), source=os.path.join(hf_dir, "config.json"))
    cfg = cfg.replace(dtype=dtype, param_dtype=param_dtype)
    abstract = abstract_state(cfg)
    # Tied checkpoints may still carry lm_head.weight (a copy of the embedding); it is not a parameter of ours.
    ignore = [r"lm_head\.weight"] if cfg.tie_embeddings else []
    ignore.append(r"model\.layers\.\d+\.self_attn\.rotary_emb\.inv_freq")
    targets = flat_params(abstract)
    with SafetensorsReader(hf_dir) as reader:
        values = import_tensors(reader, weight_rules(cfg), layer_params(targets, STACKS), source=hf_dir, ignore=ignore)
    return cfg, fill_state(abstract, stacked_params(values, targets, STACKS))


def export_hf(cfg: QwenConfig, state: Any, out_dir: str | os.PathLike, *, max_shard_bytes: int | None = None,
              source: str = "Qwen2 state") -> list[str]:
    """Write ``state`` as an HF ``Qwen2ForCausalLM`` checkpoint (safetensors + config.json); ``source`` (the
    checkpoint it came from) names where a NaN/inf parameter was found."""
    from motionvla_jax import atomic

    out_dir = os.fspath(out_dir)
    values = {name: np.asarray(v) for name, v in flat_params(state).items()}
    tensors = export_tensors(layer_params(values, STACKS), weight_rules(cfg), source=source)
    files = write_safetensors(tensors, out_dir, max_shard_bytes=max_shard_bytes)
    atomic.write_text(os.path.join(out_dir, "config.json"), json.dumps(config_to_hf(cfg), indent=2))
    return files + ["config.json"]


def verify(hf_dir: str | os.PathLike, *, seed: int = 0, batch: int = 2, length: int = 12) -> float:
    """Max |logits(ours) - logits(transformers)| on random tokens, fp32, over valid positions.

    The second row is right-padded to exercise the valid mask.
    """
    import torch
    import transformers

    hf_dir = os.fspath(hf_dir)
    cfg, state = import_hf(hf_dir)
    model = build_model(cfg, state)
    rng = np.random.default_rng(seed)
    tokens = rng.integers(0, cfg.vocab, size=(batch, length), dtype=np.int32)
    valid = np.ones((batch, length), bool)
    valid[1:, length - length // 3 :] = False
    ours = np.asarray(logits_from_tokens(model, tokens, valid))
    torch_model = transformers.AutoModelForCausalLM.from_pretrained(
        hf_dir, dtype=torch.float32, attn_implementation="eager"
    ).eval()
    with torch.no_grad():
        theirs = torch_model(
            input_ids=torch.from_numpy(tokens.astype(np.int64)), attention_mask=torch.from_numpy(valid.astype(np.int64))
        ).logits.float().numpy()
    return float(np.max(np.abs(ours - theirs)[valid]))


def logits_from_tokens(model, tokens: np.ndarray, valid: np.ndarray):
    """float32 logits of a full (uncached) forward pass over right-padded ``tokens``."""
    import jax.numpy as jnp

    return _jitted_logits()(model, jnp.asarray(tokens, jnp.int32), jnp.asarray(valid, bool))


@functools.cache
def _jitted_logits():
    import jax

    from motionvla_jax.models.qwen2 import positions_from_valid

    def forward(model, tokens, valid):
        hidden, _ = model(model.embed(tokens), positions_from_valid(valid), valid)
        return model.logits(hidden)

    return jax.jit(forward)


@dataclasses.dataclass(frozen=True)
class ResizeReport:
    old_rows: int
    new_rows: int
    initialized_ids: tuple[int, int]  # first, last id set to the mean embedding
    num_initialized: int
    mean_norm: float  # L2 norm of the mean embedding written into those rows
    untied_head: bool

    def summary(self) -> str:
        return (
            f"embedding rows {self.old_rows} -> {self.new_rows}; {self.num_initialized} rows "
            f"(ids {self.initialized_ids[0]}..{self.initialized_ids[1]}) set to the mean embedding "
            f"(norm {self.mean_norm:.4g}){'; lm_head resized too' if self.untied_head else ''}"
        )


def resize_vocab(
    cfg: QwenConfig, state: Any, *, rows: int, init_ids: Sequence[int]
) -> tuple[QwenConfig, Any, ResizeReport]:
    """Grow (or keep) the embedding to ``rows`` and set rows ``init_ids`` plus any new rows to the mean.

    The mean is taken over the old rows not in ``init_ids`` (padding rows being reused are excluded).
    An untied ``lm_head`` gets the same treatment on its output columns. Pure: returns new objects.
    """
    init = np.unique(np.asarray(list(init_ids), dtype=np.int64))
    if rows < cfg.vocab:
        raise ValueError(f"resize_vocab: cannot shrink the embedding from {cfg.vocab} to {rows} rows")
    if init.size and (init[0] < 0 or init[-1] >= rows):
        raise ValueError(f"resize_vocab: init ids {init[0]}..{init[-1]} fall outside [0, {rows})")
    values = {name: np.asarray(v) for name, v in flat_params(state).items()}
    new_ids = np.union1d(init, np.arange(cfg.vocab, rows))
    keep = np.setdiff1d(np.arange(cfg.vocab), init)
    if keep.size == 0:
        raise ValueError("resize_vocab: init ids cover every existing row; nothing left to average")

    def resized(table: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # table [vocab, D]
        mean = table[keep].astype(np.float64).mean(axis=0).astype(table.dtype)
        out = np.concatenate([table, np.zeros((rows - cfg.vocab, table.shape[1]), table.dtype)], axis=0)
        out[new_ids] = mean
        return out, mean

    values["embed_tokens.embedding"], mean = resized(values["embed_tokens.embedding"])
    if not cfg.tie_embeddings:
        values["lm_head.kernel"] = resized(values["lm_head.kernel"].T)[0].T
    new_cfg = cfg.replace(vocab=rows)
    report = ResizeReport(
        old_rows=cfg.vocab,
        new_rows=rows,
        initialized_ids=(int(new_ids[0]), int(new_ids[-1])) if new_ids.size else (-1, -1),
        num_initialized=int(new_ids.size),
        mean_norm=float(np.linalg.norm(mean.astype(np.float64))),
        untied_head=not cfg.tie_embeddings,
    )
    return new_cfg, fill_state(abstract_state(new_cfg), values), report
