"""The VLM stage end to end on a LLaVA-format conversation set the test writes: align (projector only), then
finetune (projector + LLM) from the align run, held-out loss falling; the data reader's masks and skips;
`motionvla eval vlm` on the result."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from motionvla_jax.data import llava
from motionvla_jax.data.conversation_config import ConversationConfig
from motionvla_jax.data.pipeline_config import PipelineConfig

COLOURS = {"red": (220, 30, 30), "green": (30, 200, 40), "blue": (40, 60, 230), "yellow": (230, 220, 30)}
HELD_OUT = 8


def colour_set(root: Path, n: int = 48) -> Path:
    """``n`` noisy single-colour 28 px images; a caption turn, and for some a second question turn."""
    rng = np.random.default_rng(0)
    names = list(COLOURS)
    items = []
    for i in range(n):
        name = names[i % len(names)]
        image = np.clip(np.asarray(COLOURS[name]) + rng.normal(0, 12, (28, 28, 3)), 0, 255).astype(np.uint8)
        texts = ["What colour is this picture?", f"It is {name}."]
        if i % 3 == 0:
            texts += ["Is it dark?", "No, it is a bright " + name + "."]
        items.append((image, texts))
    return llava.write_conversation_set(root, items)


def test_reader_masks_assistant_turns_only_and_counts_what_it_skips(tmp_path):
    from motionvla_jax.tokens import QWEN, load_qwen_tokenizer

    path = colour_set(tmp_path, n=4)
    records = json.loads(path.read_text())
    records.append({"id": "text-only", "conversations": records[0]["conversations"]})
    records.append({"id": "bad", "image": "images/00000.png", "conversations": [{"from": "gpt", "value": "x"}]})
    records.append({"id": "gone", "image": "images/missing.png", "conversations": records[0]["conversations"]})
    path.write_text(json.dumps(records))
    data = PipelineConfig(datasets=("colours",), data_dir=str(tmp_path), seq_len=64, image_size=28, batch_size=1,
                          shuffle=False, num_epochs=1)
    pipeline = llava.build_conversation_pipeline(data, ConversationConfig(annotations=path.name),
                                                 process_index=0, process_count=1, drop_remainder=False)
    iterator = iter(pipeline)
    batches = list(iterator)
    assert len(batches) == 4 and batches[0].images.shape == (1, 28, 28, 3)
    assert iterator.skips.counts() == {("colours", "missing_field"): 2, ("colours", "undecodable_image"): 1}
    tokenizer = load_qwen_tokenizer()
    b = batches[0]
    n = int(b.lengths[0])
    assert b.tokens[0, 0] == QWEN.im_start and "<image>" not in tokenizer.decode(b.tokens[0, :n].tolist())
    targets = tokenizer.decode(b.tokens[0, :n][b.loss_mask[0, :n]].tolist())
    assert targets == "It is red.<|im_end|>No, it is a bright red.<|im_end|>"  # both answers, no question
    long = llava.build_conversation_pipeline(data, ConversationConfig(annotations=path.name, held_out=1),
                                             process_index=0, process_count=1)
    assert long.num_records == len(records) - 1
    strict = llava.build_conversation_pipeline(
        PipelineConfig(datasets=("colours",), data_dir=str(tmp_path), seq_len=20, image_size=28, batch_size=1,
                       shuffle=False, num_epochs=1, strict=True), ConversationConfig(annotations=path.name),
        process_index=0, process_count=1)
    with pytest.raises(llava.ConversationFormatError, match=r"record 0: \d+ tokens exceed data.seq_len=20"):
        next(iter(strict))


def _run_preset(name: str, data: Path, annotations: str, workdir: Path, **init):
    """A tiny VLM preset, shortened for the test: 8 steps of 8 rows, checkpoints at steps 4 and 8."""
    import dataclasses

    from motionvla_jax.train import presets
    from motionvla_jax.train.config import CheckpointConfig, InitConfig, LogConfig
    from motionvla_jax.train.loop import train

    base = presets.get(name)
    config = base.replace(
        steps=8, batch_size=8, max_targets=24,
        data=dataclasses.replace(base.data, data_dir=str(data), seq_len=64),
        vlm=dataclasses.replace(base.vlm, annotations=annotations, held_out=HELD_OUT),
        checkpoint=CheckpointConfig(every=4, keep=2, async_save=False),
        log=LogConfig(every=4, tensorboard=False, progress=False), init=InitConfig(**init) if init else base.init)
    train(config, str(workdir))


def test_align_then_finetune_lowers_held_out_loss_and_eval_vlm_answers(tmp_path, capsys):
    from motionvla_jax import cli
    from motionvla_jax.eval.vlm import evaluate

    data = tmp_path / "data"
    path = colour_set(data)
    align, finetune = tmp_path / "align", tmp_path / "finetune"
    _run_preset("tiny-vlm-align", data, path.name, align)
    _run_preset("tiny-vlm-finetune", data, path.name, finetune, kind="checkpoint", checkpoint=str(align))
    # held-out loss of each saved step (one compiled scorer for all four: the same model shapes)
    losses = {(run.name, step): evaluate(str(run / "checkpoints" / str(step)), data_dir=str(data), show=0)["loss"]
              for run in (align, finetune) for step in (4, 8)}
    a, f = [losses["align", 4], losses["align", 8]], [losses["finetune", 4], losses["finetune", 8]]
    assert a[1] < a[0] and f[1] < f[0] < a[1], (a, f)  # align lowers it; finetune, from align, lowers it further
    capsys.readouterr()
    assert cli.main(["eval", "vlm", "--checkpoint", str(finetune), "--data-dir", str(data), "--show", "1",
                     "--max-new-tokens", "6"]) == 0
    stdout = capsys.readouterr().out
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["conversations"] == HELD_OUT and summary["num_targets"] > 0
    assert summary["loss"] == pytest.approx(f[1], rel=1e-5)
    assert len(summary["samples"]) == 1 and isinstance(summary["samples"][0]["answer"], str)
    assert stdout.splitlines()[0].startswith("vlm ") and "token accuracy" in stdout.splitlines()[0]
    assert summary["samples"][0]["reference"] in stdout.splitlines()[1]
