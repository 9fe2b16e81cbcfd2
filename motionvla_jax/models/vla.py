"""The VLA: fused DINOv2 + SigLIP patches, projected into Qwen2.5 and inserted after the first text token.

Sequence layout (Prismatic, kept so MiniVLA-style checkpoints stay loadable): ``[token 0] + P prefix
embeddings + [tokens 1..L-1]``. Text position ``t > 0`` sits at sequence position ``t + P``. Token
``t >= 1`` is predicted from the sequence position just before it, ``t + P - 1``: for ``t >= 2`` that is
text position ``t - 1`` (the batch contract), for ``t = 1`` it is the last prefix entry, as in Prismatic.
Token 0 has no predictor, so ``loss_mask[:, 0]`` is ignored. Padding comes from ``lengths`` only.

The prefix (``VLAConfig.prefix_layout``, ``P = VLAConfig.num_patches``) is, in this fixed order: the primary
camera's patches, then the wrist camera's patches (``wrist_camera=True``: both images go through the same
towers as one batch and the same projector), then one proprio token (``state_dim > 0``: the normalized state
vector through ``StateProjector``). Both are off by default, which is the paper's setup: ``P`` is then the
primary patches alone and the parameters, the random initialization and the logits are unchanged.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from motionvla_jax.models.config_base import ConfigMixin
from motionvla_jax.models.fused import FusedBackbone, check_fusable
from motionvla_jax.models.layers import Linear, gelu_exact
from motionvla_jax.models.projector import Projector
from motionvla_jax.models.qwen2 import Qwen2, QwenConfig, positions_from_valid
from motionvla_jax.models.vision import ViTConfig
from motionvla_jax.parallel.rules import constrain
from motionvla_jax.tokens.qwen import QWEN

Freeze = Literal["none", "vision"]
FREEZE_OPTIONS = ("none", "vision")


class VLAInputError(ValueError):
    """Images, tokens and lengths whose shapes do not fit together."""


@dataclasses.dataclass(frozen=True)
class VLAConfig(ConfigMixin):
    llm: QwenConfig
    dino: ViTConfig
    siglip: ViTConfig
    action_begin: int = 151665  # first of the action ids (Qwen2.5: <|extra_0|>)
    num_action_tokens: int = 256
    freeze: Freeze = "none"  # "vision": towers frozen (Prismatic vla-train); "none": all trainable (OpenVLA)
    wrist_camera: bool = False  # a second (wrist) camera through the same towers; its patches follow the primary's
    state_dim: int = 0  # > 0: a proprio vector of this length, projected into one token after the patches

    def __post_init__(self):
        for name, kind in (("llm", QwenConfig), ("dino", ViTConfig), ("siglip", ViTConfig)):
            if not isinstance(getattr(self, name), kind):
                raise ValueError(f"VLAConfig.{name} must be a {kind.__name__}, got {type(getattr(self, name)).__name__}")
        check_fusable(self.dino, self.siglip)
        if self.num_action_tokens <= 0 or self.action_begin < 0:
            raise ValueError(
                f"VLAConfig action ids need action_begin >= 0 and num_action_tokens > 0, "
                f"got {self.action_begin}, {self.num_action_tokens}"
            )
        if self.action_begin + self.num_action_tokens > self.llm.vocab:
            raise ValueError(
                f"VLAConfig action ids [{self.action_begin}, {self.action_begin + self.num_action_tokens}) "
                f"do not fit the LLM vocabulary of {self.llm.vocab}"
            )
        if self.freeze not in FREEZE_OPTIONS:
            raise ValueError(f"VLAConfig.freeze={self.freeze!r} is not one of {FREEZE_OPTIONS}")
        if not isinstance(self.wrist_camera, bool):
            raise ValueError(f"VLAConfig.wrist_camera must be true or false, got {self.wrist_camera!r}")
        if isinstance(self.state_dim, bool) or not isinstance(self.state_dim, int) or self.state_dim < 0:
            raise ValueError(f"VLAConfig.state_dim must be an int >= 0 (0 = no proprio token), got {self.state_dim!r}")

    @property
    def patches_per_image(self) -> int:
        return self.dino.num_patches

    @property
    def num_cameras(self) -> int:
        return 2 if self.wrist_camera else 1

    @property
    def prefix_layout(self) -> tuple[tuple[str, int], ...]:
        """``(part, length)`` of the prefix inserted after token 0, in sequence order."""
        parts = [("primary", self.patches_per_image)]
        if self.wrist_camera:
            parts.append(("wrist", self.patches_per_image))
        if self.state_dim:
            parts.append(("state", 1))
        return tuple(parts)

    @property
    def num_patches(self) -> int:
        """Length of the whole prefix after token 0 (every camera's patches, then the state token)."""
        return sum(length for _, length in self.prefix_layout)

    def check_data(self, data) -> None:
        """A data config (``PipelineConfig``, read by attribute: models import no data) must feed exactly the
        optional inputs this model takes; one ``ValueError`` line otherwise."""
        wrist, state = bool(getattr(data, "wrist_camera", False)), bool(getattr(data, "state", False))
        if wrist != self.wrist_camera or state != bool(self.state_dim):
            raise ValueError(f"the model takes wrist_camera={self.wrist_camera}, state_dim={self.state_dim}; the data "
                             f"config feeds wrist_camera={wrist}, state={state} (set model.wrist_camera = "
                             "data.wrist_camera, and model.state_dim to the proprio length with data.state)")

    @property
    def vision_width(self) -> int:
        return self.dino.width + self.siglip.width

    def with_precision(
        self, *, dtype: str, param_dtype: str = "float32", remat: str = "none", scan_layers: bool = True
    ) -> VLAConfig:
        """The same model with one compute dtype, master-weight dtype, remat policy and layer scanning everywhere."""
        knobs = dict(dtype=dtype, param_dtype=param_dtype, remat=remat, scan_layers=scan_layers)
        return self.replace(llm=self.llm.replace(**knobs), dino=self.dino.replace(**knobs), siglip=self.siglip.replace(**knobs))

    @classmethod
    def _fields_from_json(cls, data: dict) -> dict:
        parts = {"llm": QwenConfig, "dino": ViTConfig, "siglip": ViTConfig}
        return {k: parts[k].from_dict(v) if k in parts and isinstance(v, dict) else v for k, v in data.items()}

    @classmethod
    def preset(cls, name: str, **overrides) -> VLAConfig:
        """``tiny`` (CPU tests: tiny ViTs at 28 px, tiny Qwen) or ``0.5b``/``1.5b``/``3b`` (So400m + ViT-L, 224 px)."""
        if name == "tiny":
            # The tiny Qwen has 512 ids; the top 256 play the action ids.
            base = cls(QwenConfig.preset("tiny"), ViTConfig.preset("dinov2-tiny"), ViTConfig.preset("siglip-tiny"),
                       action_begin=256)
        elif name in ("0.5b", "1.5b", "3b"):
            base = cls(QwenConfig.preset(name), ViTConfig.preset("dinov2-l14-reg4"), ViTConfig.preset("siglip-so400m-14"))
        else:
            raise ValueError(f"unknown VLA preset {name!r}; choose from ['tiny', '0.5b', '1.5b', '3b']")
        return base.replace(**overrides)


def insert_after_first(text: jax.Array, patches: jax.Array) -> jax.Array:
    """``text [B, L, ...]`` and ``patches [B, P, ...]`` -> ``[B, P + L, ...]`` = text[:, :1] + patches + text[:, 1:]."""
    return jnp.concatenate([text[:, :1], patches.astype(text.dtype), text[:, 1:]], axis=1)


def text_valid(tokens: jax.Array, lengths: jax.Array) -> jax.Array:
    """bool ``[B, L]``: ``t < lengths[b]``."""
    return jnp.arange(tokens.shape[1], dtype=jnp.int32)[None, :] < lengths[:, None]


def frozen_filter(config: VLAConfig):
    """nnx filter of the parameters held fixed under ``config.freeze`` (matches nothing for "none")."""
    if config.freeze == "vision":
        return nnx.All(nnx.Param, nnx.PathContains("vision"))
    return nnx.Nothing


class StateProjector(nnx.Module):
    """Normalized proprio vector ``[B, S]`` -> one LLM token ``[B, 1, D]``: ``Linear(S -> D) -> GELU -> Linear(D -> D)``.

    A small MLP rather than one linear map so the token is not confined to an S-dimensional subspace of the
    embedding space (openpi projects its state with a linear map; the second layer costs D^2 parameters).
    """

    def __init__(self, state_dim: int, llm_dim: int, *, dtype=jnp.float32, param_dtype=jnp.float32, rngs: nnx.Rngs):
        common = dict(use_bias=True, dtype=dtype, param_dtype=param_dtype, rngs=rngs)
        self.fc1 = Linear(state_dim, llm_dim, axes=(None, "embed"), **common)
        self.fc2 = Linear(llm_dim, llm_dim, axes=("embed", None), **common)

    def __call__(self, state: jax.Array) -> jax.Array:
        h = gelu_exact(self.fc1(state.astype(jnp.float32)))
        return constrain(self.fc2(h)[:, None, :], ("batch", "length", "embed"))


class VLA(nnx.Module):
    def __init__(self, config: VLAConfig, rngs: nnx.Rngs):
        self.config = config
        llm = config.llm
        self.vision = FusedBackbone(config.dino, config.siglip, rngs=rngs)
        self.projector = Projector(
            config.vision_width, llm.hidden, dtype=llm.compute_dtype, param_dtype=llm.weight_dtype, rngs=rngs
        )
        self.llm = Qwen2(llm, rngs=rngs)
        if config.state_dim:  # built last: the other parts draw the same random numbers as without it
            self.state_projector = StateProjector(config.state_dim, llm.hidden, dtype=llm.compute_dtype,
                                                  param_dtype=llm.weight_dtype, rngs=rngs)

    def embed_images(self, images: jax.Array, wrist_images: jax.Array | None = None) -> jax.Array:
        """uint8 ``[B, H, W, 3]`` (and the wrist camera's) -> projected patches ``[B, cameras x patches, llm.hidden]``,
        primary patches first. Both cameras go through the towers as one batch of 2B images."""
        batch = images.shape[0]
        if wrist_images is not None:
            images = jnp.concatenate([images, wrist_images.astype(images.dtype)], axis=0)
        features = self.vision(images)
        if self.config.freeze == "vision":
            features = jax.lax.stop_gradient(features)  # no backward pass through frozen towers
        if wrist_images is not None:  # [2B, N, F] -> [B, 2N, F]: primary patches, then wrist patches
            features = jnp.concatenate([features[:batch], features[batch:]], axis=1)
        return self.projector(features)

    def check_inputs(self, images, tokens, wrist_images=None, state=None) -> None:
        """The optional inputs must be given exactly when the config uses them, with the primary image's shapes."""
        cfg = self.config
        if cfg.wrist_camera and wrist_images is None:
            raise VLAInputError("VLA: this model sees a wrist camera (VLAConfig.wrist_camera) but no wrist_images "
                                "were given (PipelineConfig.wrist_camera / the policy's wrist_image)")
        if not cfg.wrist_camera and wrist_images is not None:
            raise VLAInputError("VLA: wrist_images were given but this model has no wrist camera "
                                "(VLAConfig.wrist_camera is false)")
        if wrist_images is not None and tuple(wrist_images.shape) != tuple(images.shape):
            raise VLAInputError(f"VLA wrist_images {tuple(wrist_images.shape)} must have the primary images' shape "
                                f"{tuple(images.shape)}")
        if cfg.state_dim and state is None:
            raise VLAInputError(f"VLA: this model takes a {cfg.state_dim}-D proprio state (VLAConfig.state_dim) but "
                                "no state was given (PipelineConfig.state / the policy's state)")
        if not cfg.state_dim and state is not None:
            raise VLAInputError("VLA: a state was given but this model has no proprio token (VLAConfig.state_dim=0)")
        if state is not None and tuple(state.shape) != (tokens.shape[0], cfg.state_dim):
            raise VLAInputError(f"VLA state must be [B, {cfg.state_dim}] = [{tokens.shape[0]}, {cfg.state_dim}], "
                                f"got {tuple(state.shape)}")

    def prefill_embeds(self, images: jax.Array, tokens: jax.Array, lengths: jax.Array,
                       wrist_images: jax.Array | None = None,
                       state: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
        """``(embeds [B, P + L, D], valid [B, P + L])`` of the joint sequence, for ``generate``."""
        if tokens.ndim != 2 or lengths.shape != tokens.shape[:1]:
            raise VLAInputError(f"VLA tokens must be [B, L] and lengths [B], got {tokens.shape} and {lengths.shape}")
        if images.shape[0] != tokens.shape[0]:
            raise VLAInputError(f"VLA images batch {images.shape[0]} differs from tokens batch {tokens.shape[0]}")
        if not isinstance(lengths, jax.core.Tracer):  # concrete lengths (eager calls) are checked; traced ones can't be
            bad = np.flatnonzero((np.asarray(lengths) < 1) | (np.asarray(lengths) > tokens.shape[1]))
            if bad.size:
                row = int(bad[0])
                raise VLAInputError(f"VLA lengths[{row}] = {int(np.asarray(lengths)[row])} is outside [1, "
                                    f"{tokens.shape[1]}] (every row needs its first token; none can exceed L)")
        self.check_inputs(images, tokens, wrist_images, state)
        prefix = self.embed_images(images, wrist_images)
        if state is not None:
            prefix = jnp.concatenate([prefix, self.state_projector(state).astype(prefix.dtype)], axis=1)
        embeds = insert_after_first(self.llm.embed(tokens), prefix)
        patches_valid = jnp.ones((tokens.shape[0], self.config.num_patches), bool)
        valid = insert_after_first(text_valid(tokens, lengths), patches_valid)
        return constrain(embeds, ("batch", "length", "embed")), valid

    def hidden_states(self, images: jax.Array, tokens: jax.Array, lengths: jax.Array,
                      wrist_images: jax.Array | None = None, state: jax.Array | None = None) -> jax.Array:
        """Final-norm LLM outputs ``[B, P + L, D]`` over the joint sequence."""
        embeds, valid = self.prefill_embeds(images, tokens, lengths, wrist_images, state)
        hidden, _ = self.llm(embeds, positions_from_valid(valid), valid)
        return hidden

    def __call__(self, images: jax.Array, tokens: jax.Array, lengths: jax.Array,
                 wrist_images: jax.Array | None = None, state: jax.Array | None = None) -> jax.Array:
        """float32 logits ``[B, P + L, V]`` at every sequence position."""
        return self.llm.logits(self.hidden_states(images, tokens, lengths, wrist_images, state))

    def target_logits(
        self, images: jax.Array, tokens: jax.Array, lengths: jax.Array, index: jax.Array | None = None, *,
        wrist_images: jax.Array | None = None, state: jax.Array | None = None,
    ) -> jax.Array:
        """float32 ``[B, L - 1, V]``: row ``t - 1`` predicts ``tokens[:, t]``; computed only where needed.

        With ``index`` int ``[B, K]`` (values in ``[0, L - 1)``) only those rows: ``[B, K, V]``, entry ``k``
        predicting ``tokens[b, index[b, k] + 1]``. The vocabulary projection is then paid for K rows, not L - 1.
        """
        hidden = self.hidden_states(images, tokens, lengths, wrist_images, state)
        p, length = self.config.num_patches, tokens.shape[1]
        hidden = hidden[:, p : p + length - 1]
        if index is not None:
            hidden = jnp.take_along_axis(hidden, index[..., None].astype(jnp.int32), axis=1)
        return self.llm.logits(hidden)


def action_targets(targets: jax.Array, mask: jax.Array, *, action_begin: int, num_action_tokens: int) -> jax.Array:
    """bool ``[B, T]``: the masked-in targets that are action ids ``[action_begin, action_begin + num_action_tokens)``."""
    return mask.astype(bool) & (targets >= action_begin) & (targets < action_begin + num_action_tokens)


def token_metrics(
    logits: jax.Array, targets: jax.Array, mask: jax.Array, *, action_begin: int, num_action_tokens: int,
    end_id: int = QWEN.im_end,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Masked mean cross-entropy and greedy accuracies, split into action and motion targets: the one definition
    of each metric (docs/CONTRACTS.md), which the train and eval steps sum over micro-batches.

    ``logits [B, T, V]``, ``targets int [B, T]``, ``mask bool [B, T]``. Action targets are the action ids; motion
    targets the other masked-in ids except ``end_id``: a turn's ``<|im_end|>`` counts in the loss but in neither
    accuracy (a "w/o motion" run would otherwise report the end of its action turn as perfect motion). An accuracy
    over no targets is 0; the sums and counts come back too, so a caller can weight across batches.
    """
    mask = mask.astype(bool)
    logp = jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1)
    nll = -jnp.take_along_axis(logp, targets[..., None].astype(jnp.int32), axis=-1)[..., 0]
    count = jnp.sum(mask)
    nll_sum = jnp.sum(jnp.where(mask, nll, 0.0))
    loss = nll_sum / jnp.maximum(count, 1)
    correct = jnp.argmax(logits, axis=-1) == targets
    action = action_targets(targets, mask, action_begin=action_begin, num_action_tokens=num_action_tokens)
    motion = mask & ~action & (targets != end_id)
    n_action, n_motion = jnp.sum(action), jnp.sum(motion)
    motion_correct, action_correct = jnp.sum(correct & motion), jnp.sum(correct & action)
    metrics = {
        "loss": loss,
        "motion_accuracy": motion_correct / jnp.maximum(n_motion, 1),
        "action_accuracy": action_correct / jnp.maximum(n_action, 1),
        "num_motion_targets": n_motion,
        "num_action_targets": n_action,
        "num_targets": count,
        "nll_sum": nll_sum,
        "motion_correct": motion_correct,
        "action_correct": action_correct,
    }
    return loss, metrics


def first_targets(mask: jax.Array, max_targets: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The first ``max_targets`` True positions of each row of ``mask [B, T]``.

    Returns ``(index int32 [B, K], kept bool [B, K], dropped int32 [])``: ``index[b, k]`` is the ``k``-th
    target of row ``b`` where ``kept[b, k]`` (filler 0 elsewhere), ``dropped`` counts targets past the first K.
    """
    mask = mask.astype(bool)
    count = jnp.sum(mask, axis=1, dtype=jnp.int32)
    # A stable sort of "not a target" brings each row's targets to the front in their original order.
    order = jnp.argsort(~mask, axis=1, stable=True)
    k = min(max_targets, mask.shape[1])
    index = order[:, :k].astype(jnp.int32)
    kept = jnp.arange(k, dtype=jnp.int32)[None, :] < count[:, None]
    if k < max_targets:  # fewer positions than max_targets: pad to the static size asked for
        pad = max_targets - k
        index = jnp.pad(index, ((0, 0), (0, pad)))
        kept = jnp.pad(kept, ((0, 0), (0, pad)))
    dropped = jnp.sum(jnp.maximum(count - max_targets, 0), dtype=jnp.int32)
    return jnp.where(kept, index, 0), kept, dropped


def optional_inputs(batch) -> dict[str, jax.Array | None]:
    """``{"wrist_images", "state"}`` of a ``Batch`` (``None`` where absent), as ``target_logits`` keywords."""
    wrist, state = getattr(batch, "wrist_images", None), getattr(batch, "state", None)
    return {"wrist_images": None if wrist is None else jnp.asarray(wrist),
            "state": None if state is None else jnp.asarray(state)}


def batch_logits(model: VLA, batch, *, max_targets: int | None = None
                 ) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """``(logits, targets, mask, dropped)`` at the next-token targets of a ``Batch``: the masked-in ones only.

    ``max_targets``: compute LLM logits only at the first ``max_targets`` targets of each row (static
    ``[B, max_targets, V]`` instead of ``[B, L - 1, V]``; with a 151,936-id vocabulary the full logits
    dominate memory and time). The result equals the full computation whenever no row has more targets;
    ``dropped`` counts the targets that did not fit (always 0 without ``max_targets``), so a trainer can refuse a
    batch that loses targets.
    """
    if max_targets is not None and (isinstance(max_targets, bool) or not isinstance(max_targets, int)
                                    or max_targets < 1):
        raise ValueError(f"loss_fn max_targets must be a positive int or None, got {max_targets!r}")
    tokens = jnp.asarray(batch.tokens)
    lengths = jnp.asarray(batch.lengths)
    images = jnp.asarray(batch.images)
    extra = optional_inputs(batch)
    mask = jnp.asarray(batch.loss_mask)[:, 1:] & text_valid(tokens, lengths)[:, 1:]
    targets = tokens[:, 1:]
    dropped = jnp.zeros((), jnp.int32)
    if max_targets is None:
        logits = model.target_logits(images, tokens, lengths, **extra)
    else:
        index, mask, dropped = first_targets(mask, max_targets)
        logits = model.target_logits(images, tokens, lengths, index, **extra)
        targets = jnp.take_along_axis(targets, index, axis=1)
    return logits, targets, mask, dropped


def loss_fn(model: VLA, batch, *, max_targets: int | None = None) -> tuple[jax.Array, dict[str, jax.Array]]:
    """``(loss, metrics)`` of a ``Batch``: ``batch_logits`` then ``token_metrics`` (the train step's own two
    halves), plus ``dropped_targets``."""
    logits, targets, mask, dropped = batch_logits(model, batch, max_targets=max_targets)
    cfg = model.config
    loss, metrics = token_metrics(logits, targets, mask, action_begin=cfg.action_begin,
                                  num_action_tokens=cfg.num_action_tokens)
    return loss, {**metrics, "dropped_targets": dropped}


def _architecture(cfg):
    """A sub-config with the run-time knobs (precision, remat, scanning) neutralized: what must agree for weights to fit."""
    return cfg.replace(dtype="float32", param_dtype="float32", remat="none", scan_layers=True)


def load_parts(model: VLA, **parts) -> None:
    """Put imported weights into ``model`` in place: ``llm=``, ``dino=``, ``siglip=`` each a
    ``(config, state)`` pair as ``convert.<kind>.import_hf`` returns it. The configs must describe the
    same architecture as the model's (precision may differ: floats are cast to the model's dtype)."""
    for name, (cfg, state) in parts.items():
        if name not in ("llm", "dino", "siglip"):
            raise ValueError(f"load_parts: unknown part {name!r}; expected llm, dino or siglip")
        want = getattr(model.config, name)
        if _architecture(cfg) != _architecture(want):
            raise ValueError(
                f"load_parts: the imported {name} config {cfg} does not match the model's {want} "
                "(for a vision tower, import with image_size= the model's image size)"
            )
        target = model.llm if name == "llm" else getattr(model.vision, name)
        dtype = want.weight_dtype
        nnx.update(target, jax.tree.map(lambda x: jnp.asarray(x, dtype), state))
