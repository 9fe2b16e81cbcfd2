"""A checkpoint as a callable robot policy: image + instruction (+ optional motion text) -> 7-D action + motion text.

Why one class in front of three parts: a policy is only correct if inference repeats training exactly, so every step
reuses the training code instead of a copy, and each step has one module a reader can find:
``policy.inputs`` (observation -> model inputs: ``data.augment``'s evaluation path, ``tokens.PromptBuilder`` with the
checkpoint's prompt config, the proprio vector normalized with the dataset's ``state`` statistics),
``policy.decode`` (one jitted program: vision, prefill, FSM-constrained KV-cached decode under ``policy.grammar``),
``policy.outputs`` (tokens -> motion phrase, action bins, de-normalized action). ``Policy`` wires them for one
checkpoint and owns its metadata. A checkpoint with a wrist camera / proprio token (``VLAConfig.wrist_camera`` /
``state_dim``) also takes the wrist frame and the raw state vector; its metadata says so, so clients know what to
send. ``prepare`` + ``infer_prepared`` let a caller check each request once, alone, before batching (the server).
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from typing import Any

from motionvla_jax.policy.decode import Decoder
from motionvla_jax.policy.grammar import build_grammar
from motionvla_jax.policy.inputs import (Fields, InputPreparer, PolicyInputError, Row, center_crop_params,
                                         select_statistics)
from motionvla_jax.policy.outputs import BatchResult, PolicyResult, decode_outputs
from motionvla_jax.tokens import ActionTokenizer, PromptBuilder, load_qwen_tokenizer

__all__ = ["Policy", "PolicyResult", "BatchResult", "PolicyInputError", "Row", "select_statistics"]

METADATA_FORMAT = "motionvla-policy/1"
ACTION_LAYOUT = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper")


def _control_hz(name: str) -> float | None:
    from motionvla_jax.data import registry

    try:
        return float(registry.get(name).fps)
    except (KeyError, ValueError):
        return None


def _temperature(value: float) -> float:
    if not value >= 0:
        raise PolicyInputError(f"temperature must be >= 0, got {value}")
    return float(value)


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
        self.temperature = _temperature(temperature)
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
        if prompt_bucket < 1:
            raise PolicyInputError(f"prompt_bucket must be >= 1, got {prompt_bucket}")
        # Prompts are right-padded to a multiple of prompt_bucket (at most prompt_len): a handful of static shapes,
        # each compiled once, instead of paying the whole training seq_len in every prefill.
        self.prompt_bucket = int(prompt_bucket)
        self.inputs = InputPreparer(
            image_size=self.image_size, crop=center_crop_params(data.augment_config) if self.center_crop else None,
            wrist_camera=self.wrist_camera, state_dim=self.state_dim, state_statistics=self.state_statistics,
            builder=self.builder, grammar=self.grammar, stage=self.stage, skip_motion=self.skip_motion,
            prompt_len=self.prompt_len, prompt_bucket=self.prompt_bucket)
        self.decoder = Decoder(model, self.grammar, seed=seed)
        self.max_new_tokens = self.decoder.max_new_tokens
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

    def reset(self) -> None:
        """Stateless between calls (openpi ``BasePolicy`` interface)."""

    # ---- inputs (policy.inputs) -----------------------------------------------------------------------------------
    def prepare_image(self, image, *, field: str = "image"):
        """uint8 [H, W, 3] -> uint8 [S, S, 3], the pipeline's evaluation path (resize, or centre crop + resize)."""
        return self.inputs.prepare_image(image, field=field)

    def prepare_state(self, state, *, field: str = "state"):
        """The raw proprio vector [S] -> float32 [S] normalized with the training statistics (as the pipeline does)."""
        return self.inputs.prepare_state(state, field=field)

    def check_observation(self, wrist_image, state, *, wrist_field: str = "wrist_image",
                          state_field: str = "state") -> None:
        """The optional inputs this checkpoint needs are present (inputs it does not use are ignored)."""
        self.inputs.check_observation(wrist_image, state, wrist_field=wrist_field, state_field=state_field)

    def prompt_ids(self, instruction: str, motion: str | None = None, *, field: str = "instruction"):
        """The prompt the model continues, built by the training prompt code."""
        return self.inputs.prompt_ids(instruction, motion, field=field)

    def checked_prompt(self, instruction: str, motion: str | None = None, *, field: str = "instruction"):
        """``prompt_ids`` that also fit this policy's static ``prompt_len``."""
        return self.inputs.checked_prompt(instruction, motion, field=field)

    def check_motion(self, motion, row: int | None = None) -> str | None:
        """The motion override if valid for this checkpoint (None for no override); else ``PolicyInputError``."""
        return self.inputs.check_motion(motion, row)

    def padded_length(self, length: int) -> int:
        """The static prompt width a prompt of ``length`` tokens is padded to."""
        return self.inputs.padded_length(length)

    def prepare(self, image, instruction: str, *, motion: str | None = None, wrist_image=None, state=None,
                fields: Fields = Fields()) -> Row:
        """One request checked and prepared once (``PolicyInputError`` naming ``fields``' names); ``infer_prepared``
        runs such rows without checking them again."""
        return self.inputs.row(image, instruction, motion, wrist_image=wrist_image, state=state, fields=fields)

    # ---- inference ------------------------------------------------------------------------------------------------
    def infer(self, image, instruction: str, *, motion: str | None = None, wrist_image=None, state=None,
              temperature: float | None = None) -> PolicyResult:
        """One control step. ``motion``: a motion phrase to condition the action on (generation of motion skipped).
        ``wrist_image`` (uint8 [H, W, 3]) and ``state`` (the raw proprio vector): required where the checkpoint
        uses them (``metadata["cameras"]``, ``metadata["state"]``), prepared exactly as in training."""
        t0 = time.perf_counter()
        temperature = self.temperature if temperature is None else _temperature(temperature)
        row = self.prepare(image, instruction, motion=motion, wrist_image=wrist_image, state=state)
        return self.infer_prepared([row], temperature, started=t0).row(0)

    def infer_batch(self, images, instructions: Sequence[str], motions: Sequence[str | None] | None = None, *,
                    wrist_images=None, states=None, temperature: float | None = None) -> BatchResult:
        """B control steps at once (one compiled program per batch size); ``wrist_images`` / ``states``: B each."""
        t0 = time.perf_counter()
        if isinstance(instructions, str):
            raise PolicyInputError("instructions must be a sequence of str, one per image")
        batch = len(instructions)
        if len(images) != batch or batch == 0:
            raise PolicyInputError(f"images ({len(images)}) and instructions ({batch}) must be equally many, >= 1")
        if motions is None:
            motions = [None] * batch
        if len(motions) != batch:
            raise PolicyInputError(f"motions ({len(motions)}) must have one entry (text or None) per image ({batch})")
        self.check_observation(wrist_images, states, wrist_field="wrist_images", state_field="states")
        for name, values in (("wrist_images", wrist_images), ("states", states)):
            if values is not None and len(values) != batch:
                raise PolicyInputError(f"{name} ({len(values)}) must have one entry per image ({batch})")
        temperature = self.temperature if temperature is None else _temperature(temperature)
        pick = lambda values, b: None if values is None else values[b]  # noqa: E731
        rows = [self.prepare(images[b], instructions[b], motion=motions[b], wrist_image=pick(wrist_images, b),
                             state=pick(states, b), fields=Fields.at(b)) for b in range(batch)]
        return self.infer_prepared(rows, temperature, started=t0)

    def infer_prepared(self, rows: Sequence[Row], temperature: float | None = None, *,
                       started: float | None = None) -> BatchResult:
        """Rows from ``prepare`` -> one batch through decoding and the outputs; ``started``: when preparation began
        (``timing["preprocess_ms"]`` counts from there)."""
        t0 = time.perf_counter() if started is None else started
        temperature = self.temperature if temperature is None else _temperature(temperature)
        inputs = self.inputs.stack(rows)
        t1 = time.perf_counter()
        tokens, counts = self.decoder(inputs, temperature)
        t2 = time.perf_counter()
        result = decode_outputs(self.grammar, self.action_tokenizer, self.action_statistics, tokens, counts,
                                [row.start for row in rows], [row.motion for row in rows],
                                generates_motion=self.generates_motion, generates_actions=self.generates_actions)
        t3 = time.perf_counter()
        result.timing.update(preprocess_ms=1e3 * (t1 - t0), infer_ms=1e3 * (t2 - t1), total_ms=1e3 * (t3 - t0))
        return result

    def compiled_programs(self) -> int:
        """Programs compiled so far for this policy's step: one per (prompt bucket, batch size, greedy/sampling),
        shared with other policies of the same model graph and grammar."""
        return self.decoder.compiled_programs()
