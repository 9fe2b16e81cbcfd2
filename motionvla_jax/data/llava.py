"""LLaVA-1.5 conversation data for the VLM stage: the released JSON formats -> ``Batch``es through grain.

Both released formats are one JSON list of ``{"id", "image", "conversations": [{"from": "human"|"gpt", "value"}]}``:
the instruction mixture (``llava_v1_5_mix665k.json``, multi-turn) and the caption-style pretraining set
(``blip_laion_cc_sbu_558k.json``, one ``<image>`` prompt and its caption). ``image`` is a path relative to the image
root. The ``<image>`` placeholder is removed from the text: the image goes in as Prismatic puts it, as patch
embeddings after the first token. Conversations are rendered with the Qwen chat template (``tokens.PromptBuilder
.chat``: system turn, then user / assistant turns), and only the assistant turns (their text and ``<|im_end|>``)
are targets. Images take the evaluation path of the robot data (``augment.decode_image`` + ``augment.resize``:
resize-naive to the model's size; each tower normalizes its own pixels), so the VLM sees what the VLA will.

Skipped and counted (the data pipeline's ``SkipCounter``; ``strict`` raises instead): a record without an image
(LLaVA's text-only ShareGPT rows: the VLA always has an image prefix), a malformed record, an image that does not
decode, a conversation longer than ``seq_len``. The last ``held_out`` conversations of the file are split ``val``,
the rest ``train``; the order is the file's, shuffled per epoch for training. Batches carry no actions: their action
fields are zeros and their statistics the identity (mask all false), so action metrics stay at their empty value.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import grain
import numpy as np

from motionvla_jax.atomic import read_json
from motionvla_jax.batch import Batch
from motionvla_jax.data import augment, skips
from motionvla_jax.data.conversation_config import ConversationConfig
from motionvla_jax.data.pipeline_config import PipelineConfig

logger = logging.getLogger(__name__)

ROLES = {"human": "user", "user": "user", "gpt": "assistant", "assistant": "assistant"}
IMAGE_TAG = "<image>"
# Conversation data hold no actions: the identity bounds with every dimension masked out (not de-normalized).
NO_ACTION_STATISTICS = {"q01": [-1.0] * 7, "q99": [1.0] * 7, "mean": [0.0] * 7, "std": [1.0] * 7,
                        "min": [-1.0] * 7, "max": [1.0] * 7, "mask": [False] * 7}


class ConversationFormatError(ValueError):
    """A conversation file or record that is not LLaVA's format; the message names the file and the record."""


@dataclasses.dataclass(frozen=True)
class Conversation:
    index: int  # position in the file
    image: str | None
    turns: tuple[tuple[str, str], ...]  # (user|assistant, text)


def _resolve(root: str, path: str) -> str:
    return path if os.path.isabs(path) else os.path.join(root, path)


def parse_record(record: Any, index: int, source: str) -> Conversation:
    """One record of the list, checked: turns alternate user / assistant, starting with the user, ending with the
    assistant; ``<image>`` is removed from the text."""
    where = f"{source}: record {index}"
    if not isinstance(record, dict) or not isinstance(record.get("conversations"), list):
        raise ConversationFormatError(f"{where}: expected an object with a 'conversations' list")
    turns = []
    for k, turn in enumerate(record["conversations"]):
        if not isinstance(turn, dict) or turn.get("from") not in ROLES or not isinstance(turn.get("value"), str):
            raise ConversationFormatError(f"{where}: conversations[{k}] needs 'from' (human/gpt) and a string 'value'")
        role = ROLES[turn["from"]]
        if role != ("user" if k % 2 == 0 else "assistant"):
            raise ConversationFormatError(f"{where}: conversations[{k}] is {turn['from']!r}; turns must alternate "
                                          f"human, gpt, ...")
        text = turn["value"].replace(IMAGE_TAG, "").strip()
        turns.append((role, text))
    if not turns or turns[-1][0] != "assistant" or any(not t for _, t in turns if _ == "assistant"):
        raise ConversationFormatError(f"{where}: needs at least one human/gpt pair, ending with a non-empty answer")
    image = record.get("image")
    if image is not None and not isinstance(image, str):
        raise ConversationFormatError(f"{where}: 'image' must be a path string, got {type(image).__name__}")
    return Conversation(index=index, image=image, turns=tuple(turns))


def read_conversations(path: str) -> list[Any]:
    """The raw record list of a LLaVA JSON file; one ``ConversationFormatError`` line when it is not a list."""
    records = read_json(path, expect=list, error=ConversationFormatError)
    if not records:
        raise ConversationFormatError(f"{path}: holds no conversations")
    return records


class ConversationLoader:
    """Record index -> the model's input dict, or ``None`` (skipped, counted) — the grain map of the pipeline."""

    def __init__(self, data: PipelineConfig, conversations: ConversationConfig, records: Sequence[Any],
                 counter: skips.SkipCounter):
        from motionvla_jax.tokens import PromptBuilder, PromptConfig, load_qwen_tokenizer

        self.data, self.records, self.counter = data, records, counter
        self.name = data.datasets[0]
        self.source = _resolve(data.data_dir, conversations.annotations)
        self.image_root = _resolve(data.data_dir, conversations.image_dir or "")
        self.builder = PromptBuilder(load_qwen_tokenizer(data.tokenizer_path),
                                     PromptConfig(system=data.prompt_config.system))

    def _skip(self, reason: str, err: Exception) -> None:
        if self.data.strict:
            raise err
        self.counter.add(self.name, reason)
        logger.debug("%s", err)

    def __call__(self, index: int) -> dict[str, np.ndarray] | None:
        from motionvla_jax.tokens import QWEN, pad_prompts

        try:
            conv = parse_record(self.records[index], index, self.source)
        except ConversationFormatError as err:
            self._skip("missing_field", err)
            return None
        if conv.image is None:
            self._skip("missing_field", ConversationFormatError(f"{self.source}: record {index} has no image (a "
                                                                f"text-only conversation)"))
            return None
        path = _resolve(self.image_root, conv.image)
        try:
            with open(path, "rb") as fh:
                image = augment.resize(augment.decode_image(fh.read(), self.data.image_size), self.data.image_size)
        except (OSError, ValueError) as err:  # PIL raises UnidentifiedImageError (an OSError) for non-images
            self._skip("undecodable_image", ConversationFormatError(f"{self.source}: record {index}: image {path} "
                                                                    f"cannot be read ({err})"))
            return None
        prompt = self.builder.chat(list(conv.turns))
        if len(prompt) > self.data.seq_len:
            self._skip("prompt_too_long", ConversationFormatError(
                f"{self.source}: record {index}: {len(prompt)} tokens exceed data.seq_len={self.data.seq_len}"))
            return None
        padded = pad_prompts([prompt], self.data.seq_len, pad_id=QWEN.pad)
        return {"image": np.asarray(image, np.uint8), "tokens": padded.tokens[0], "length": padded.lengths[0],
                "loss_mask": padded.loss_mask[0]}


class ConversationIterator(grain.DatasetIterator):
    """Yields ``Batch``es; the state is grain's position and the skip counts (restored with a checkpoint)."""

    def __init__(self, parent: grain.DatasetIterator, counter: skips.SkipCounter):
        super().__init__(parent)
        self.skips = counter

    def __next__(self) -> Batch:
        element = next(self._parent)
        self.skips.maybe_log()
        b = element["tokens"].shape[0]
        return Batch(images=element["image"], tokens=element["tokens"].astype(np.int32),
                     lengths=element["length"].astype(np.int32), loss_mask=element["loss_mask"].astype(bool),
                     actions=np.zeros((b, 7), np.float32), motion_codes=np.zeros((b, 6), np.int8),
                     dataset_index=np.zeros((b,), np.int32))

    def get_state(self) -> dict[str, Any]:
        return {"data": self._parent.get_state(), "skips": self.skips.to_state()}

    def set_state(self, state: Mapping[str, Any]) -> None:
        self._parent.set_state(state["data"])
        self.skips.load_state(state["skips"])


class _Batches(grain.IterDataset):
    def __init__(self, parent: grain.IterDataset, counter: skips.SkipCounter):
        super().__init__(parent)
        self.counter = counter

    def __iter__(self) -> ConversationIterator:
        return ConversationIterator(self._parent.__iter__(), self.counter)


@dataclasses.dataclass
class ConversationPipeline:
    """The conversation counterpart of ``data.pipeline.Pipeline`` (``datasets``, ``statistics``, ``iter``)."""

    config: PipelineConfig
    dataset: grain.IterDataset
    num_records: int

    @property
    def datasets(self) -> tuple[str, ...]:
        return self.config.datasets[:1]

    @property
    def statistics(self) -> dict[str, Mapping[str, Any]]:
        return {self.config.datasets[0]: {"action": dict(NO_ACTION_STATISTICS)}}

    def __iter__(self) -> ConversationIterator:
        return iter(self.dataset)


def split_indices(total: int, held_out: int, split: str, *, source: str) -> np.ndarray:
    """Record indices of ``split``: ``val`` the last ``held_out``, ``train`` the others."""
    if held_out >= total:
        raise ConversationFormatError(f"{source}: vlm.held_out={held_out} leaves no training conversation of {total}")
    if split == "train":
        return np.arange(total - held_out)
    if split == "val" and held_out:
        return np.arange(total - held_out, total)
    raise ConversationFormatError(f"{source}: no split {split!r} (splits: train, and val with vlm.held_out > 0)")


def build_conversation_pipeline(data: PipelineConfig, conversations: ConversationConfig, *,
                                process_index: int | None = None, process_count: int | None = None,
                                drop_remainder: bool = True) -> ConversationPipeline:
    """The grain graph: this process's share of the split's records, shuffled per epoch (``data.shuffle``),
    repeated (``data.num_epochs``; None = forever), loaded, skipped records dropped, batched (the last, smaller
    batch of a finite pass kept with ``drop_remainder=False``)."""
    import jax

    source = _resolve(data.data_dir, conversations.annotations)
    records = read_conversations(source)
    index = split_indices(len(records), conversations.held_out, data.split, source=source)
    process_index = jax.process_index() if process_index is None else process_index
    process_count = jax.process_count() if process_count is None else process_count
    index = index[process_index::process_count]
    counter = skips.SkipCounter(data.datasets[:1], log_every_s=data.log_every_s)
    loader = ConversationLoader(data, conversations, records, counter)
    ds = grain.MapDataset.source(index.tolist())
    if data.shuffle:
        ds = ds.shuffle(seed=data.seed)
    ds = ds.repeat(data.num_epochs).map(loader)
    it = ds.to_iter_dataset().filter(lambda x: x is not None).batch(data.batch_size, drop_remainder=drop_remainder)
    return ConversationPipeline(config=data, dataset=_Batches(it, counter), num_records=int(index.size))


def open_pipeline(data: PipelineConfig, conversations: ConversationConfig):
    """The pipeline a run reads: LLaVA conversations when ``conversations.annotations`` is set (the VLM stage),
    else the RLDS episodes of ``data.datasets``."""
    if not conversations.enabled:
        from motionvla_jax.data.pipeline import build_pipeline

        return build_pipeline(data)
    return build_conversation_pipeline(data, conversations)


def write_conversation_set(root: str | os.PathLike, conversations: Sequence[tuple[np.ndarray, Sequence[str]]],
                           *, name: str = "conversations.json") -> Path:
    """A LLaVA-format set on disk: ``root/images/NNNNN.png`` and ``root/name`` with one record per
    ``(uint8 image, [human, gpt, human, gpt, ...])``; the first human turn starts with ``<image>\\n``."""
    from PIL import Image

    from motionvla_jax.atomic import ensure_dir, write_text

    root = ensure_dir(root)
    ensure_dir(root / "images")
    records = []
    for i, (image, texts) in enumerate(conversations):
        file = f"images/{i:05d}.png"
        Image.fromarray(np.asarray(image, np.uint8), "RGB").save(root / file)
        turns = [{"from": "human" if k % 2 == 0 else "gpt", "value": (f"{IMAGE_TAG}\n" if k == 0 else "") + t}
                 for k, t in enumerate(texts)]
        records.append({"id": f"{i:05d}", "image": file, "conversations": turns})
    import json

    write_text(root / name, json.dumps(records))
    return root / name
