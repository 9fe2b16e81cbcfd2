"""`motionvla eval vlm`: a VLM-stage checkpoint on held-out LLaVA conversations, and its answers to a few images.

Loss and token accuracy are the training objective's: next-token cross-entropy and greedy accuracy over the
assistant turns only (their text and ``<|im_end|>``), every target position scored (no ``max_targets`` cap), summed
over the whole split and divided once. The answers are greedy continuations of each shown conversation's prompt
(every turn before its last answer, then ``<|im_start|>assistant\\n``), up to ``<|im_end|>``, printed beside the
reference answer.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


@functools.cache
def _sums_fn():
    from flax import nnx

    from motionvla_jax.models.vla import text_valid

    @nnx.jit
    def sums(model, images, tokens, lengths, loss_mask):
        logits = model.target_logits(images, tokens, lengths)
        mask = loss_mask[:, 1:] & text_valid(tokens, lengths)[:, 1:]
        targets = tokens[:, 1:]
        logp = jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1)
        nll = -jnp.take_along_axis(logp, targets[..., None], axis=-1)[..., 0]
        correct = jnp.argmax(logits, axis=-1) == targets
        return jnp.sum(jnp.where(mask, nll, 0.0)), jnp.sum(correct & mask), jnp.sum(mask)

    return sums


def answer(model, builder, tokenizer, image: np.ndarray, turns, *, max_new_tokens: int) -> str:
    """The greedy answer to the last user turn of ``turns`` (the conversation up to its last answer)."""
    from motionvla_jax.models.generate import generate
    from motionvla_jax.tokens import QWEN

    ids = np.concatenate([builder.chat(list(turns)).ids, builder.headers["assistant"]]).astype(np.int32)
    embeds, valid = model.prefill_embeds(jnp.asarray(image[None]), jnp.asarray(ids[None]),
                                         jnp.asarray([ids.size], jnp.int32))
    out = generate(model.llm, embeds, valid, max_new_tokens=max_new_tokens, eos_id=QWEN.im_end)
    n = int(out.num_tokens[0])
    new = [int(t) for t in np.asarray(out.tokens[0, :n]) if int(t) != QWEN.im_end]
    return tokenizer.decode(new)


def evaluate(checkpoint: str, *, data_dir: str, annotations: str | None = None, image_dir: str | None = None,
             held_out: int | None = None, split: str = "val", batch_size: int = 8, show: int = 3,
             max_new_tokens: int = 32) -> dict[str, Any]:
    """``{"loss", "token_accuracy", "num_targets", "conversations", "skipped", "samples": [...]}``."""
    from motionvla_jax.data.llava import ConversationLoader, build_conversation_pipeline, parse_record, \
        read_conversations, split_indices, _resolve
    from motionvla_jax.train.checkpoint import load_inference

    loaded = load_inference(checkpoint)
    config, model = loaded.config, loaded.model
    changes = {k: v for k, v in (("annotations", annotations), ("image_dir", image_dir), ("held_out", held_out))
               if v is not None}
    vlm = dataclasses.replace(config.vlm, **changes)
    if not vlm.enabled:
        raise ValueError(f"{checkpoint}: not a VLM-stage run (its vlm.annotations is unset); pass --annotations")
    data = dataclasses.replace(config.data, data_dir=data_dir, split=split, shuffle=False, num_epochs=1,
                               batch_size=batch_size)
    pipeline = build_conversation_pipeline(data, vlm, process_index=0, process_count=1, drop_remainder=False)
    nll = correct = count = rows = 0.0
    iterator = iter(pipeline)
    for batch in iterator:
        out = _sums_fn()(model, jnp.asarray(batch.images), jnp.asarray(batch.tokens), jnp.asarray(batch.lengths),
                         jnp.asarray(batch.loss_mask))
        nll, correct, count = nll + float(out[0]), correct + float(out[1]), count + float(out[2])
        rows += batch.batch_size
    if not rows:
        raise ValueError(f"{_resolve(data_dir, vlm.annotations)}: split {split!r} yields no usable conversation "
                         f"({iterator.skips.summary()})")
    source = _resolve(data_dir, vlm.annotations)
    records = read_conversations(source)
    loader = ConversationLoader(data, vlm, records, iterator.skips)
    samples = []
    for index in split_indices(len(records), vlm.held_out, split, source=source).tolist():
        if len(samples) >= show:
            break
        element = loader(index)
        if element is None:
            continue
        conv = parse_record(records[index], index, source)
        samples.append({"index": index, "question": conv.turns[-2][1], "reference": conv.turns[-1][1],
                        "answer": answer(model, loader.builder, loader.builder.tokenizer, element["image"],
                                         conv.turns[:-1], max_new_tokens=max_new_tokens)})
    return {"checkpoint": loaded.path, "split": split, "loss": nll / max(count, 1.0),
            "token_accuracy": correct / max(count, 1.0), "num_targets": int(count), "conversations": int(rows),
            "skipped": iterator.skips.total(), "samples": samples}
