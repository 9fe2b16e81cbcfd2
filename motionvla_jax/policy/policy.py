"""A checkpoint as a callable robot policy: image + instruction (+ optional motion text) -> 7-D action + motion text.

Why one class owns all of it: a policy is only correct if inference repeats training exactly, so every step reuses
the training code instead of a copy: the image goes through ``data.augment`` (the pipeline's evaluation path), the
prompt through ``tokens.PromptBuilder`` with the checkpoint's prompt config and tokenizer, the action bins through
``tokens.ActionTokenizer`` and the de-normalization through ``data.normalize`` with the dataset's statistics.
Decoding is one jitted program with static shapes (vision, prefill, FSM-constrained KV-cached decode), compiled once
per batch size; the grammar (``policy.grammar``) makes every output a valid motion phrase and 7 valid action ids.
A checkpoint with a wrist camera / proprio token (``VLAConfig.wrist_camera`` / ``state_dim``) also takes the wrist
frame (same image path) and the raw state vector (normalized with the dataset's ``state`` statistics, as
``data/records.py`` does); its metadata says so, so clients know what to send.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
import time
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from motionvla_jax.data import augment as image_ops
from motionvla_jax.data.normalize import normalize_actions, unnormalize_actions
from motionvla_jax.models.generate import decode_fsm
from motionvla_jax.motion.text import text_to_code
from motionvla_jax.policy.grammar import GrammarError, build_grammar, check_motion_text
from motionvla_jax.tokens import QWEN, ActionTokenizer, PromptBuilder, PromptError, load_qwen_tokenizer

METADATA_FORMAT = "motionvla-policy/1"
ACTION_LAYOUT = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper")


class PolicyInputError(ValueError):
    """A bad argument to the policy: names the argument (image, instruction, motion, unnorm_key, ...)."""


@dataclasses.dataclass(frozen=True)
class PolicyResult:
    action: np.ndarray | None  # float32 [7] de-normalized (None for a pretrain, motion-only checkpoint)
    motion: str  # the generated or overridden motion phrase; "" for an action_only checkpoint
    motion_code: np.ndarray | None  # int8 [6]
    action_ids: np.ndarray | None  # int32 [7]
    normalized: np.ndarray | None  # float32 [7] bin centres in [-1, 1]
    motion_overridden: bool
    timing: dict[str, float]


@dataclasses.dataclass(frozen=True)
class BatchResult:
    actions: np.ndarray | None  # float32 [B, 7]
    motions: list[str]
    motion_codes: np.ndarray | None  # int8 [B, 6]
    action_ids: np.ndarray | None  # int32 [B, 7]
    normalized: np.ndarray | None  # float32 [B, 7]
    overridden: np.ndarray  # bool [B]
    num_tokens: np.ndarray  # int32 [B] generated tokens per row
    timing: dict[str, float]

    def row(self, b: int) -> PolicyResult:
        pick = lambda a: None if a is None else a[b]  # noqa: E731
        return PolicyResult(action=pick(self.actions), motion=self.motions[b], motion_code=pick(self.motion_codes),
                            action_ids=pick(self.action_ids), normalized=pick(self.normalized),
                            motion_overridden=bool(self.overridden[b]), timing=self.timing)


def _policy_step(graphdef, state, images, tokens, lengths, start_states, fsm, key, temperature, wrist_images=None,
                 proprio=None, *, max_new_tokens, cache_size, greedy):
    """Vision towers + projector + prefill + FSM decode as one program (wrist images / proprio: None when unused)."""
    model = nnx.merge(graphdef, state)
    embeds, valid = model.prefill_embeds(images, tokens, lengths, wrist_images, proprio)
    out = decode_fsm(model.llm, embeds, valid, key, temperature, fsm, start_states,
                     max_new_tokens=max_new_tokens, cache_size=cache_size, greedy=greedy)
    return out.tokens, out.num_tokens, out.finished


@functools.lru_cache(maxsize=64)
def _program(graphdef, max_new_tokens: int, cache_size: int, greedy: bool):
    """The jitted step for one model graph and decode shape, shared by every policy of that graph (one compile)."""
    return jax.jit(functools.partial(_policy_step, graphdef, max_new_tokens=max_new_tokens, cache_size=cache_size,
                                     greedy=greedy))


def select_statistics(statistics: Mapping[str, Any], unnorm_key: str | None) -> tuple[str, Mapping[str, Any]]:
    """(key, action statistics) of the dataset whose scale the policy de-normalizes with."""
    keys = sorted(statistics)
    if not keys:
        raise PolicyInputError("unnorm_key: the checkpoint holds no dataset statistics")
    if unnorm_key is None:
        if len(keys) > 1:
            raise PolicyInputError(f"unnorm_key: the checkpoint holds statistics of {keys}; pass one of them")
        unnorm_key = keys[0]
    if unnorm_key not in statistics:
        raise PolicyInputError(f"unnorm_key: {unnorm_key!r} is not in the checkpoint's statistics {keys}")
    entry = statistics[unnorm_key]
    action = entry.get("action", entry) if isinstance(entry, Mapping) else None
    if not isinstance(action, Mapping) or not {"q01", "q99"} <= set(action):
        raise PolicyInputError(f"unnorm_key: statistics of {unnorm_key!r} lack action q01/q99")
    return unnorm_key, action


def _control_hz(name: str) -> float | None:
    from motionvla_jax.data import registry

    try:
        return float(registry.get(name).fps)
    except (KeyError, ValueError):
        return None


class Policy:
    """``infer(image, instruction, *, motion=None) -> PolicyResult``; ``infer_batch`` for many environments."""

    def __init__(self, model, config, statistics: Mapping[str, Any], *, unnorm_key: str | None = None,
                 tokenizer=None, temperature: float = 0.0, seed: int = 0, center_crop: bool | None = None,
                 prompt_len: int | None = None, prompt_bucket: int = 16, checkpoint: str | None = None,
                 step: int | None = None, skip_motion: bool = False, observation: Mapping[str, Any] | None = None):
        data = config.data if hasattr(config, "data") else config  # TrainConfig or PipelineConfig
        self.config, self.data_config, self.model = config, data, model
        self.stage = data.stage
        vla = model.config
        if vla.dino.image_size != data.image_size:
            raise PolicyInputError(f"config: the model's towers take {vla.dino.image_size} px images, the data "
                                   f"config says image_size={data.image_size}")
        self.image_size = int(data.image_size)
        if not temperature >= 0:
            raise PolicyInputError(f"temperature must be >= 0, got {temperature}")
        self.temperature = float(temperature)
        self.unnorm_key, self.action_statistics = select_statistics(statistics, unnorm_key)
        self.statistics = statistics
        self.wrist_camera, self.state_dim = bool(vla.wrist_camera), int(vla.state_dim)
        try:
            vla.check_data(data)
        except ValueError as err:
            raise PolicyInputError(f"config: {err}") from None
        self.state_statistics = None
        if self.state_dim:
            entry = statistics[self.unnorm_key]
            self.state_statistics = entry.get("state") if isinstance(entry, Mapping) else None
            if not isinstance(self.state_statistics, Mapping) or len(self.state_statistics.get("q01", ())) \
                    != self.state_dim:
                raise PolicyInputError(f"unnorm_key: statistics of {self.unnorm_key!r} lack a {self.state_dim}-D "
                                       "'state' entry (the proprio q01/q99 the model was trained with)")
        crop_scale = float(data.augment_config.crop_scale)
        trained_crop = bool(data.augment) and crop_scale < 1.0
        self.center_crop = trained_crop if center_crop is None else bool(center_crop)
        self.crop_scale = crop_scale if self.center_crop else 1.0
        self._crop = self._center_crop_params(data.augment_config) if self.center_crop else None

        tokenizer = tokenizer if tokenizer is not None else load_qwen_tokenizer(data.tokenizer_path)
        self.action_tokenizer = ActionTokenizer(begin_id=vla.action_begin, num_bins=vla.num_action_tokens)
        self.builder = PromptBuilder(tokenizer, data.prompt_config, self.action_tokenizer)
        self.grammar = build_grammar(self.builder, with_actions=self.stage != "pretrain")
        self.generates_motion = self.stage != "action_only"
        self.generates_actions = self.stage != "pretrain"
        # skip_motion: a motion + action checkpoint decodes its action straight after the instruction, as the
        # "action_only" prompt does, without generating the motion text first (an override still conditions it).
        if skip_motion and self.stage != "finetune":
            raise PolicyInputError(f"skip_motion: only a finetune (motion + action) checkpoint can skip its motion "
                                   f"text; this one is {self.stage}")
        self.skip_motion = bool(skip_motion)
        self.prompt_len = int(prompt_len or data.seq_len)
        # The cap is the longest path from the motion start even for action_only: the while loop stops at the
        # final state anyway, and finetune / action_only policies of one model then share one compiled program.
        self.max_new_tokens = self.grammar.max_new_tokens("motion")
        self._fsm = self.grammar.fsm()
        self._graphdef, self._state = nnx.split(model)
        if prompt_bucket < 1:
            raise PolicyInputError(f"prompt_bucket must be >= 1, got {prompt_bucket}")
        # Prompts are right-padded to a multiple of prompt_bucket (at most prompt_len): a handful of static shapes,
        # each compiled once, instead of paying the whole training seq_len in every prefill.
        self.prompt_bucket = int(prompt_bucket)
        self._programs: dict[tuple[int, bool], Any] = {}
        self._base_key = jax.random.key(seed)
        self._calls = itertools.count()
        self.checkpoint, self.step = checkpoint, step
        self.observation_facts = dict(observation or {})  # {dataset: facts} the training run recorded
        self._prev_total_ms: float | None = None

    @classmethod
    def from_checkpoint(cls, path: str, *, unnorm_key: str | None = None, step: int | None = None, **kwargs) -> Policy:
        """A workdir (latest step) or a step directory, through ``train.checkpoint.load_inference``."""
        from motionvla_jax.train.checkpoint import load_inference

        ckpt = load_inference(path, step=step)
        return cls(ckpt.model, ckpt.config, ckpt.statistics, unnorm_key=unnorm_key, checkpoint=str(ckpt.path),
                   step=int(ckpt.step), observation=ckpt.observation, **kwargs)

    @staticmethod
    def _center_crop_params(config: image_ops.AugmentConfig) -> image_ops.AugmentParams:
        """The training crop's size (area ``crop_scale``, aspect ``crop_ratio``) placed at the centre."""
        h = math.sqrt(config.crop_scale / config.crop_ratio)
        w = math.sqrt(config.crop_scale * config.crop_ratio)
        box = ((1 - w) / 2, (1 - h) / 2, (1 + w) / 2, (1 + h) / 2)
        return dataclasses.replace(image_ops.IDENTITY, crop=box)

    # ---- metadata -------------------------------------------------------------------------------------------------
    @property
    def metadata(self) -> dict[str, Any]:
        """What a client needs to drive a robot or simulator with this checkpoint (JSON/msgpack-serializable)."""
        from motionvla_jax.policy.observation import observation_metadata

        return {
            "format": METADATA_FORMAT,
            "checkpoint": self.checkpoint, "step": self.step,
            "config_name": getattr(self.config, "name", None),
            "stage": self.stage,
            "generates_motion": self.generates_motion, "generates_actions": self.generates_actions,
            "image_size": self.image_size,
            "center_crop": self.center_crop, "crop_scale": self.crop_scale,
            "cameras": ["primary", "wrist"] if self.wrist_camera else ["primary"],
            "image_keys": {"primary": "observation/image"} | (
                {"wrist": "observation/wrist_image"} if self.wrist_camera else {}),
            "state": None if not self.state_dim else {
                "key": "observation/state", "dim": self.state_dim,
                "normalization": "bounds_q99 with the unnorm_key dataset's 'state' q01/q99 (the dataset's raw "
                                 "proprio vector, e.g. LIBERO's EEF position 3, axis-angle 3, finger positions 2)"},
            "prefix_layout": [[part, length] for part, length in self.model.config.prefix_layout],
            "datasets": list(self.data_config.datasets),
            "unnorm_keys": sorted(self.statistics), "unnorm_key": self.unnorm_key,
            "control_hz": _control_hz(self.unnorm_key),
            "action_dim": self.builder.config.action_dim,
            "action": {
                "layout": list(ACTION_LAYOUT),
                "frame": "end-effector delta in the dataset's own base frame, as standardized (CONTRACTS.md)",
                "units": "the dataset's units after standardization (m, rad for the OXE/LIBERO EEF_POS sets)",
                "gripper": "absolute, 1 = open, 0 = close (bin centre 0.0 or 0.996); clients map to their robot",
                "normalization": "bounds_q99 with the unnorm_key dataset's q01/q99; mask-false dims pass through",
            },
            "motion": {"vocabulary": len(self.grammar.motion_ids), "example": "move forward down, close gripper",
                       "override": self.generates_motion},
            "temperature": self.temperature,
            "observation": observation_metadata(self, self.observation_facts),
        }

    def reset(self) -> None:
        """Stateless between calls (openpi ``BasePolicy`` interface)."""

    # ---- inputs ---------------------------------------------------------------------------------------------------
    def prepare_image(self, image, *, field: str = "image") -> np.ndarray:
        """uint8 [H, W, 3] -> uint8 [S, S, 3], the pipeline's evaluation path (resize, or centre crop + resize)."""
        array = np.asarray(image)
        if array.dtype != np.uint8 or array.ndim != 3 or array.shape[-1] != 3 or min(array.shape[:2]) < 1:
            raise PolicyInputError(f"{field} must be uint8 [H, W, 3], got {array.dtype} {list(array.shape)}")
        return image_ops.prepare_image(image_ops.decode_image(np.ascontiguousarray(array)), self.image_size,
                                       self._crop)

    def prepare_state(self, state, *, field: str = "state") -> np.ndarray:
        """The raw proprio vector [S] -> float32 [S] normalized with the training statistics (as the pipeline does)."""
        array = np.asarray(state)
        if array.ndim != 1 or array.shape[0] != self.state_dim or array.dtype.kind not in "fiu":
            raise PolicyInputError(f"{field} must be a numeric [{self.state_dim}] vector (the dataset's proprio "
                                   f"state), got {array.dtype} {list(array.shape)}")
        if not np.all(np.isfinite(array)):
            raise PolicyInputError(f"{field} holds non-finite values {array.tolist()}")
        return normalize_actions(array.astype(np.float32), self.state_statistics)

    def check_observation(self, wrist_image, state, *, wrist_field: str = "wrist_image",
                          state_field: str = "state") -> None:
        """The optional inputs this checkpoint needs are present (inputs it does not use are ignored)."""
        if self.wrist_camera and wrist_image is None:
            raise PolicyInputError(f"{wrist_field} is required: this checkpoint sees a wrist camera")
        if self.state_dim and state is None:
            raise PolicyInputError(f"{state_field} is required: this checkpoint takes a {self.state_dim}-D "
                                   "proprio state")

    def prompt_ids(self, instruction: str, motion: str | None = None, *, field: str = "instruction") -> np.ndarray:
        """The prompt the model continues, built by the training prompt code."""
        if not isinstance(instruction, str):
            raise PolicyInputError(f"{field} must be a str, got {type(instruction).__name__}")
        try:
            if motion is None:
                return self.builder.for_inference(instruction, "action_only" if self.skip_motion else self.stage)
            # system + user + motion turns exactly as training writes them, then the assistant header
            turns = self.builder.build(instruction, "pretrain", motion=motion).ids
            return np.concatenate([turns, self.builder.headers["assistant"]]).astype(np.int32)
        except PromptError as err:
            raise PolicyInputError(f"{field}: {err}") from None

    def checked_prompt(self, instruction: str, motion: str | None = None, *, field: str = "instruction") -> np.ndarray:
        """``prompt_ids`` that also fit this policy's static ``prompt_len``."""
        ids = self.prompt_ids(instruction, motion, field=field)
        if len(ids) > self.prompt_len:
            raise PolicyInputError(f"{field}: the prompt has {len(ids)} tokens, more than this policy's "
                                   f"prompt_len={self.prompt_len}")
        return ids

    def check_motion(self, motion, row: int | None = None) -> str | None:
        """The motion override if valid for this checkpoint (None for no override); else ``PolicyInputError``."""
        where = "motion" if row is None else f"motions[{row}]"
        if motion is None or (isinstance(motion, str) and motion == ""):
            return None
        if not self.generates_motion:
            raise PolicyInputError(f"{where}: this {self.stage} checkpoint does not condition on motion text")
        if not self.generates_actions:
            raise PolicyInputError(f"{where}: a pretrain checkpoint only generates motion; nothing to condition")
        try:
            return check_motion_text(motion, field=where)
        except GrammarError as err:
            raise PolicyInputError(str(err)) from None

    # ---- inference ------------------------------------------------------------------------------------------------
    def infer(self, image, instruction: str, *, motion: str | None = None, wrist_image=None, state=None,
              temperature: float | None = None) -> PolicyResult:
        """One control step. ``motion``: a motion phrase to condition the action on (generation of motion skipped).
        ``wrist_image`` (uint8 [H, W, 3]) and ``state`` (the raw proprio vector): required where the checkpoint
        uses them (``metadata["cameras"]``, ``metadata["state"]``), prepared exactly as in training."""
        motion = self.check_motion(motion, None)
        self.check_observation(wrist_image, state)
        return self._run([image], [instruction], [motion], temperature, single=True,
                         wrist_images=None if wrist_image is None else [wrist_image],
                         states=None if state is None else [state]).row(0)

    def infer_batch(self, images, instructions: Sequence[str], motions: Sequence[str | None] | None = None, *,
                    wrist_images=None, states=None, temperature: float | None = None) -> BatchResult:
        """B control steps at once (one compiled program per batch size); ``wrist_images`` / ``states``: B each."""
        if isinstance(instructions, str):
            raise PolicyInputError("instructions must be a sequence of str, one per image")
        batch = len(instructions)
        if len(images) != batch or batch == 0:
            raise PolicyInputError(f"images ({len(images)}) and instructions ({batch}) must be equally many, >= 1")
        if motions is None:
            motions = [None] * batch
        if len(motions) != batch:
            raise PolicyInputError(f"motions ({len(motions)}) must have one entry (text or None) per image ({batch})")
        motions = [self.check_motion(m, b) for b, m in enumerate(motions)]
        self.check_observation(wrist_images, states, wrist_field="wrist_images", state_field="states")
        for name, values in (("wrist_images", wrist_images), ("states", states)):
            if values is not None and len(values) != batch:
                raise PolicyInputError(f"{name} ({len(values)}) must have one entry per image ({batch})")
        return self._run(images, list(instructions), motions, temperature, single=False, wrist_images=wrist_images,
                         states=states)

    def _run(self, images, instructions, motions, temperature, *, single: bool, wrist_images=None,
             states=None) -> BatchResult:
        t0 = time.perf_counter()
        temperature = self.temperature if temperature is None else float(temperature)
        if not temperature >= 0:
            raise PolicyInputError(f"temperature must be >= 0, got {temperature}")
        batch = len(instructions)
        pixels = np.stack([self.prepare_image(im, field="image" if single else f"images[{b}]")
                           for b, im in enumerate(images)])
        wrist = None
        if self.wrist_camera:
            wrist = jnp.asarray(np.stack([self.prepare_image(im, field="wrist_image" if single else f"wrist_images[{b}]")
                                          for b, im in enumerate(wrist_images)]))
        proprio = None
        if self.state_dim:
            proprio = jnp.asarray(np.stack([self.prepare_state(v, field="state" if single else f"states[{b}]")
                                            for b, v in enumerate(states)]))
        prompts = [self.checked_prompt(instruction, motion, field="instruction" if single else f"instructions[{b}]")
                   for b, (instruction, motion) in enumerate(zip(instructions, motions))]
        width = self.padded_length(max(len(ids) for ids in prompts))
        tokens = np.full((batch, width), QWEN.pad, np.int32)
        lengths = np.zeros(batch, np.int32)
        starts = np.zeros(batch, np.int32)
        for b, (ids, motion) in enumerate(zip(prompts, motions)):
            tokens[b, : len(ids)] = ids
            lengths[b] = len(ids)
            starts[b] = self.grammar.action_start if motion is not None or not self.generates_motion \
                or self.skip_motion else self.grammar.motion_start
        t1 = time.perf_counter()
        key = jax.random.fold_in(self._base_key, next(self._calls))
        greedy = temperature == 0.0
        out_tokens, counts, finished = self._program(width, greedy)(
            self._state, jnp.asarray(pixels), jnp.asarray(tokens), jnp.asarray(lengths), jnp.asarray(starts),
            self._fsm, key, jnp.float32(max(temperature, 1e-6)), wrist, proprio)
        out_tokens, counts, finished = np.asarray(out_tokens), np.asarray(counts), np.asarray(finished)
        t2 = time.perf_counter()
        if not finished.all():  # the cap is the grammar's longest path, so this means a broken machine
            raise GrammarError(f"decoding did not finish within {self.max_new_tokens} tokens: {out_tokens.tolist()}")
        texts, action_ids = [], []
        for b in range(batch):
            start = "action" if starts[b] == self.grammar.action_start else "motion"
            generated, actions = self.grammar.parse(out_tokens[b, : counts[b]], start=start)
            texts.append(motions[b] if motions[b] is not None else (generated or ""))
            action_ids.append(actions)
        result = self._finish(texts, action_ids, np.asarray([m is not None for m in motions]), counts)
        t3 = time.perf_counter()
        timing = {"preprocess_ms": 1e3 * (t1 - t0), "infer_ms": 1e3 * (t2 - t1), "total_ms": 1e3 * (t3 - t0)}
        return dataclasses.replace(result, timing=timing)

    def _finish(self, texts, action_ids, overridden, counts) -> BatchResult:
        codes = np.stack([text_to_code(t) for t in texts]) if self.generates_motion and all(texts) else None
        if not self.generates_actions:
            return BatchResult(None, texts, codes, None, None, overridden, counts, {})
        ids = np.stack(action_ids).astype(np.int32)
        normalized = self.action_tokenizer.decode(ids)
        actions = unnormalize_actions(normalized, self.action_statistics)
        return BatchResult(actions.astype(np.float32), texts, codes, ids, normalized.astype(np.float32), overridden,
                           counts, {})

    def padded_length(self, length: int) -> int:
        """The static prompt width a prompt of ``length`` tokens is padded to."""
        return min(-(-length // self.prompt_bucket) * self.prompt_bucket, self.prompt_len)

    def _program(self, width: int, greedy: bool):
        key = (width, greedy)
        if key not in self._programs:
            cache_size = self.model.config.num_patches + width + self.max_new_tokens - 1
            self._programs[key] = _program(self._graphdef, self.max_new_tokens, cache_size, greedy)
        return self._programs[key]

    def compiled_programs(self) -> int:
        """Programs compiled so far for this policy's step: one per (prompt bucket, batch size, greedy/sampling),
        shared with other policies of the same model graph and grammar."""
        return sum(program._cache_size() for program in set(self._programs.values()))
