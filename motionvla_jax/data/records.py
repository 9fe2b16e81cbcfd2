"""One training record from one (dataset, episode, step) row: the per-sample work of the input pipeline.

``SampleLoader`` keeps a per-process LRU cache of standardized episodes together with their motion codes, which are
computed once per episode with the dataset's fps and q01/q99 (no offline label files). Then per step: normalize the
action, build the stage's prompt and loss mask, pad to ``seq_len``, decode the image, resize / augment it. Bad
records come back as ``Skipped`` markers (or raise, in strict mode).
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import threading
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import grain
import numpy as np

from motionvla_jax import motion
from motionvla_jax.data import augment as image_ops
from motionvla_jax.data import errors, index, skips
from motionvla_jax.data.episode import StandardEpisode
from motionvla_jax.data.normalize import normalize_actions
from motionvla_jax.data.pipeline_config import MotionLabeler, PipelineConfig
from motionvla_jax.tokens import QWEN, ActionTokenizer, PromptBuilder

logger = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class DatasetPlan:
    """One dataset of the mixture after indexing: where its steps are and the numbers its records need."""

    name: str
    fps: float
    index: index.StepIndex
    action_statistics: Mapping[str, Any]  # the OpenVLA "action" entry: q01, q99, min, max, mask
    motion_q01: np.ndarray  # quantiles of the labeler's input signal (state deltas or actions)
    motion_q99: np.ndarray
    motion_signal: str = "states"  # the labeler's input, resolved: "states" (the path where recorded) or "actions"
    labeler: MotionLabeler | None = None  # None = PipelineConfig.labeler_for(name)
    state_statistics: Mapping[str, Any] | None = None  # the "state" entry (raw proprio q01/q99), with config.state


class Skipped(NamedTuple):
    """What ``SampleLoader`` returns instead of a record it cannot use."""

    dataset_index: int
    reason: str
    detail: str = ""  # the error's message (names episode, step, field): said when a whole run of records is bad


def motion_signal(episode: StandardEpisode, signal: str = "states") -> np.ndarray:
    """The labeler's input: with "states", the realized path where the episode records it (`motion.state_signal`:
    position steps and base-frame rotation steps of the end-effector state, the gripper command), else, and with
    "actions", the standardized actions (Bridge's are already its state deltas)."""
    if signal == "states" and episode.states is not None:
        return motion.state_signal(episode.states[:, :3], episode.actions, episode.states[:, 3:6],
                                   source=episode.dataset, episode=_int_or_none(episode.episode))
    return episode.actions


def motion_signal_code(signal: str) -> tuple:
    """What keys the index cache, which holds the q01/q99 of the labeler's input: which signal, and the source of
    the code that computes it and its quantiles (strings are used as they are, functions and modules by source)."""
    from motionvla_jax.motion import normalize, rotation

    return (f"signal={signal}", motion_signal, motion.from_states, motion.state_signal, rotation, normalize)


def episode_motion_codes(episode: StandardEpisode, plan: DatasetPlan, config: PipelineConfig) -> np.ndarray:
    """int8 [T, 6] motion codes of one standardized episode: the dataset's labeler run on the whole episode."""
    labeler = plan.labeler if plan.labeler is not None else config.labeler_for(plan.name)
    settings = labeler.fixed_config(plan.motion_q01, plan.motion_q99) if labeler.method == "fixed" else labeler.config
    on_path = plan.motion_signal == "states" and episode.states is not None
    if labeler.method == "adaptive" and settings is None:
        # Physical-unit speed floors only where the signal really is the path in metres, never on actions.
        settings = motion.default_config("states" if on_path else "actions")
    return motion.label(motion_signal(episode, plan.motion_signal), plan.fps, plan.motion_q01, plan.motion_q99,
                        method=labeler.method, config=settings, source=plan.name,
                        episode=_int_or_none(episode.episode))


def _int_or_none(value) -> int | None:
    return value if isinstance(value, int) else None


class BackendTokenizer:
    """The Rust tokenizer inside a HF fast tokenizer, with the two methods ``PromptBuilder`` calls.

    Worker processes rebuild it from its JSON in about a second, instead of importing transformers and
    rebuilding the Qwen tokenizer (several seconds per worker).
    """

    def __init__(self, backend):
        self.backend = backend

    @classmethod
    def from_hf(cls, tokenizer) -> BackendTokenizer:
        return cls(tokenizer.backend_tokenizer)

    def encode(self, text: str, add_special_tokens: bool = False) -> list[int]:
        return self.backend.encode(text, add_special_tokens=add_special_tokens).ids

    def convert_tokens_to_ids(self, token: str) -> int | None:
        return self.backend.token_to_id(token)

    def __getstate__(self):
        return {"json": self.backend.to_str()}

    def __setstate__(self, state):
        from tokenizers import Tokenizer

        self.backend = Tokenizer.from_str(state["json"])


class SampleLoader(grain.transforms.RandomMap):
    """(dataset, episode, step) row + RNG -> one training record (dict of numpy arrays), or a ``Skipped``.

    Picklable: worker processes get the plans, the tokenizer and reopen the sources; the prompt builder and the
    episode cache are built lazily in each process.
    """

    def __init__(self, config: PipelineConfig, plans: Sequence[DatasetPlan], sources: Sequence[Sequence],
                 tokenizer: BackendTokenizer):
        self.config = config
        self.plans = tuple(plans)
        self.sources = tuple(sources)
        self.tokenizer = tokenizer
        self._local: dict[str, Any] | None = None

    def __getstate__(self):
        return {"config": self.config, "plans": self.plans, "sources": self.sources, "tokenizer": self.tokenizer}

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._local = None

    def _process_local(self) -> dict[str, Any]:
        if self._local is None:
            self._local = {"prompts": PromptBuilder(self.tokenizer, self.config.prompt_config),
                           "actions": ActionTokenizer(), "cache": collections.OrderedDict(),
                           "lock": threading.Lock()}
        return self._local

    def episode(self, dataset_index: int, episode: int) -> tuple[StandardEpisode, np.ndarray]:
        """The standardized episode and its motion codes, from the LRU cache or loaded and labelled once."""
        local = self._process_local()
        cache, key = local["cache"], (dataset_index, episode)
        with local["lock"]:
            if key in cache:
                cache.move_to_end(key)
                return cache[key]
        loaded = self.sources[dataset_index][episode]
        entry = (loaded, episode_motion_codes(loaded, self.plans[dataset_index], self.config))
        with local["lock"]:
            cache[key] = entry
            while len(cache) > self.config.cache_episodes:
                cache.popitem(last=False)
        return entry

    def random_map(self, row: np.ndarray, rng: np.random.Generator) -> dict[str, np.ndarray] | Skipped:
        dataset_index, episode, step = (int(v) for v in row)
        try:
            return self.record(dataset_index, episode, step, rng)
        except (errors.DataError, motion.MotionInputError) as err:
            if self.config.strict:
                raise
            logger.debug("skipping record: %s", err)
            return Skipped(dataset_index, skips.reason_of(err), str(err))

    def record(self, dataset_index: int, episode: int, step: int,
               rng: np.random.Generator | None) -> dict[str, np.ndarray]:
        """The record of one step; ``rng=None`` (or ``config.augment=False``) gives the evaluation image."""
        config, plan, local = self.config, self.plans[dataset_index], self._process_local()
        loaded, codes = self.episode(dataset_index, episode)
        action = normalize_actions(loaded.actions[step], plan.action_statistics)
        stage = config.stage
        if config.motion_drop_rate and rng is not None and rng.random() < config.motion_drop_rate:
            stage = "action_only"  # the motion turn dropped (PipelineConfig.motion_drop_rate)
        prompt = local["prompts"].build(loaded.instruction, stage, motion=motion.code_to_text(codes[step]),
                                        action_ids=local["actions"].encode(action))
        if len(prompt) > config.seq_len:
            raise skips.PromptTooLongError(f"the prompt needs {len(prompt)} tokens, seq_len is {config.seq_len}",
                                           dataset=plan.name, episode=episode, step=step, field="tokens")
        tokens = np.full(config.seq_len, QWEN.pad, np.int32)
        mask = np.zeros(config.seq_len, bool)
        tokens[:len(prompt)] = prompt.ids
        mask[:len(prompt)] = prompt.loss_mask
        state = None
        if config.state:
            if loaded.proprio is None:
                raise errors.MissingFieldError("the config uses a proprio state but the episode has none",
                                               dataset=plan.name, episode=episode, step=step, field="proprio")
            width, expected = loaded.proprio.shape[-1], len(plan.state_statistics["q01"])
            if width != expected:  # else a bare shape ValueError from the normalization, naming nothing
                raise errors.ShapeError(f"the proprio vector has {width} values, the dataset's 'state' statistics "
                                        f"{expected}", dataset=plan.name, episode=episode, step=step, field="proprio")
            state = normalize_actions(loaded.proprio[step], plan.state_statistics)
        image = load_image(loaded, step, config.image_size)  # after the cheap checks: decoding costs the most
        augment = config.augment and rng is not None
        params = image_ops.sample_params(rng, config.augment_config) if augment else None
        record = {"image": image_ops.prepare_image(image, config.image_size, params), "tokens": tokens,
                  "length": np.int32(len(prompt)), "loss_mask": mask, "action": action.astype(np.float32),
                  "motion_code": codes[step].astype(np.int8), "dataset_index": np.int32(dataset_index)}
        if config.wrist_camera:  # its own augmentation draw, after the primary's (which stays as without a wrist)
            wrist = load_image(loaded, step, config.image_size, wrist=True)
            wrist_params = image_ops.sample_params(rng, config.augment_config) if augment else None
            record["wrist_image"] = image_ops.prepare_image(wrist, config.image_size, wrist_params)
        if state is not None:
            record["state"] = state.astype(np.float32)
        return record


def load_image(episode: StandardEpisode, step: int, size: int, *, wrist: bool = False):
    """The step's primary (or wrist) image as an RGB PIL image; an undecodable one raises ``ImageDecodeError`` with
    its place."""
    field = "wrist_image" if wrist else "image"
    images = episode.wrist_images if wrist else episode.images
    if images is None:
        raise errors.MissingFieldError("the config uses a wrist camera but the episode was loaded without one",
                                       dataset=episode.dataset, episode=episode.episode, step=step, field=field)
    try:
        return image_ops.decode_image(images[step], size)
    except (OSError, SyntaxError, ValueError) as err:
        data = images[step]
        raise errors.ImageDecodeError(f"cannot decode image ({len(data)} bytes): {err}", dataset=episode.dataset,
                                      episode=episode.episode, step=step, field=field) from None
