"""Qwen2.5 tokenizer layout, action binning against a per-value reference, and prompt ids/masks per stage."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from motionvla_jax.tokens import (QWEN, SYSTEM_TEXT, ActionTokenError, ActionTokenizer, PromptBuilder, PromptConfig,
                                  PromptError, load_qwen_tokenizer, pad_prompts, prompt_for_inference)


@pytest.fixture(scope="module")
def tokenizer():
    return load_qwen_tokenizer()


@pytest.fixture(scope="module")
def builder(tokenizer):
    return PromptBuilder(tokenizer)


def test_qwen25_layout_with_action_tokens(tokenizer):
    assert len(tokenizer) == 151921 == QWEN.vocab_size
    ids = tokenizer.convert_tokens_to_ids
    assert ids("<|endoftext|>") == 151643 and ids("<|im_start|>") == 151644 and ids("<|im_end|>") == 151645
    assert ids("<|file_sep|>") == 151664 and ids("<|extra_0|>") == 151665 and ids("<|extra_255|>") == 151920
    assert tokenizer.eos_token == "<|im_end|>" and tokenizer.pad_token_id == QWEN.pad == QWEN.endoftext
    assert tokenizer.encode("Hello, world!", add_special_tokens=False) == [9707, 11, 1879, 0]
    assert tokenizer.encode("<|im_start|>user<|extra_7|>", add_special_tokens=False) == [151644, 872, 151672]
    assert QWEN.embedding_rows == 151936 and QWEN.embedding_rows % 64 == 0
    assert load_qwen_tokenizer() is tokenizer  # cached in-process


def reference_encode(value, begin=151665, bins=256):
    """OpenVLA's rule for one value: clip, digitize against linspace(-1, 1, bins), id = begin + bins - digit."""
    edges = [-1 + 2 * k / (bins - 1) for k in range(bins)]
    a = min(max(value, -1.0), 1.0)
    digit = sum(1 for e in edges if e <= a)  # numpy's digitize: edges[d-1] <= a < edges[d]
    return begin + bins - digit


def reference_decode(token, begin=151665, bins=256):
    edges = np.linspace(-1, 1, bins)
    j = min(max(begin + bins - token - 1, 0), bins - 2)
    return (edges[j] + edges[j + 1]) / 2


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(-1.5, 1.5, allow_nan=False), min_size=1, max_size=7))
def test_encode_decode_match_reference(values):
    tok = ActionTokenizer()
    ids = tok.encode(np.array(values))
    assert ids.dtype == np.int32
    assert ids.tolist() == [reference_encode(v) for v in values]
    np.testing.assert_allclose(tok.decode(ids), [reference_decode(i) for i in ids], atol=1e-7)


def test_worked_values_and_reversed_ids():
    tok = ActionTokenizer()
    ids = tok.encode(np.array([-1.0, 0.0, 0.5, 1.0]))
    assert ids.tolist() == [151920, 151793, 151729, 151665]
    np.testing.assert_allclose(tok.decode(ids), [-0.996078, 0.0, 0.501961, 0.996078], atol=1e-6)


def test_encode_decode_are_inverse_on_bin_centres():
    tok = ActionTokenizer()
    centres = tok.centers
    assert centres.shape == (255,)
    ids = tok.encode(centres)
    np.testing.assert_array_equal(tok.decode(ids), centres)
    assert len(set(ids.tolist())) == 255
    np.testing.assert_array_equal(tok.encode(tok.decode(ids)), ids)


def test_bad_action_values_and_ids():
    tok = ActionTokenizer()
    with pytest.raises(ActionTokenError, match="not action tokens"):
        tok.decode(np.array([151664]))
    with pytest.raises(ActionTokenError, match="non-finite"):
        tok.encode(np.array([np.nan]))
    assert isinstance(ActionTokenError("x"), ValueError)


# --- prompts --------------------------------------------------------------------------------------------------

ACTIONS = ActionTokenizer().encode(np.array([0.1, -0.2, 0.3, 0.0, 0.9, -1.0, 1.0]))
MOTION = "move forward, move down, close gripper"


def rendered(turns):
    return "".join(f"<|im_start|>{role}\n{content}<|im_end|>\n" for role, content in turns)


def action_text(ids):
    return "".join(f"<|extra_{i - QWEN.action_begin}|>" for i in ids)


def expected_turns(stage, instruction="pick up the red block"):
    turns = [("system", SYSTEM_TEXT), ("user", f"What action should the robot take to {instruction}?")]
    if stage != "action_only":
        turns.append(("motion", MOTION))
    if stage != "pretrain":
        turns.append(("assistant", action_text(ACTIONS)))
    return turns


@pytest.mark.parametrize("stage", ["pretrain", "finetune", "action_only"])
def test_ids_equal_tokenizing_the_rendered_chat(tokenizer, builder, stage):
    prompt = builder.build("Pick up the red block", stage, motion=MOTION, action_ids=ACTIONS)
    assert prompt.ids.dtype == np.int32 and prompt.loss_mask.dtype == bool
    assert prompt.ids.shape == prompt.loss_mask.shape
    assert prompt.ids.tolist() == tokenizer.encode(rendered(expected_turns(stage)), add_special_tokens=False)


@pytest.mark.parametrize("stage,targets", [
    ("pretrain", [MOTION]),
    ("finetune", [MOTION, action_text(ACTIONS)]),
    ("action_only", [action_text(ACTIONS)]),
])
def test_loss_mask_selects_exactly_the_stage_targets(tokenizer, builder, stage, targets):
    prompt = builder.build("pick up the red block", stage, motion=MOTION, action_ids=ACTIONS)
    expected = np.zeros(len(prompt), bool)
    text_ids = prompt.ids.tolist()
    for target in targets:  # each target run is followed by its turn's <|im_end|>
        piece = tokenizer.encode(target, add_special_tokens=False) + [QWEN.im_end]
        starts = [i for i in range(len(text_ids)) if text_ids[i:i + len(piece)] == piece]
        assert len(starts) == 1
        expected[starts[0]:starts[0] + len(piece)] = True
    np.testing.assert_array_equal(prompt.loss_mask, expected)
    assert (prompt.ids[prompt.loss_mask] == QWEN.im_end).sum() == len(targets)
    if stage == "action_only":
        assert "motion" not in tokenizer.decode(prompt.ids)
    masked_actions = ActionTokenizer().is_action(prompt.ids[prompt.loss_mask]).sum()
    assert masked_actions == (0 if stage == "pretrain" else 7)


def test_context_end_tokens_option_adds_system_and_user_ends(tokenizer):
    plain = PromptBuilder(tokenizer).build("open the drawer", "pretrain", motion=MOTION)
    marked = PromptBuilder(tokenizer, PromptConfig(train_context_end_tokens=True)).build(
        "open the drawer", "pretrain", motion=MOTION)
    np.testing.assert_array_equal(plain.ids, marked.ids)
    extra = np.flatnonzero(marked.loss_mask & ~plain.loss_mask)
    end_positions = np.flatnonzero(plain.ids == QWEN.im_end)
    np.testing.assert_array_equal(extra, end_positions[:2])  # the system and user turns' <|im_end|>
    assert not (plain.loss_mask & ~marked.loss_mask).any()


def test_prompt_for_inference_is_the_training_prefix(tokenizer, builder):
    full = builder.build("pick up the red block", "finetune", motion=MOTION, action_ids=ACTIONS)
    prefix = prompt_for_inference(tokenizer, "pick up the red block")
    assert tokenizer.decode(prefix).endswith("<|im_start|>motion\n")
    np.testing.assert_array_equal(full.ids[:len(prefix)], prefix)
    assert not full.loss_mask[:len(prefix)].any()
    baseline = builder.for_inference("pick up the red block", "action_only")
    assert tokenizer.decode(baseline).endswith("<|im_start|>assistant\n")


def test_prompt_errors(builder):
    with pytest.raises(PromptError, match="unknown stage"):
        builder.build("x", "stage3", motion=MOTION)
    with pytest.raises(PromptError, match="motion"):
        builder.build("x", "pretrain")
    with pytest.raises(PromptError, match="7 action token ids"):
        builder.build("x", "finetune", motion=MOTION, action_ids=ACTIONS[:6])
    with pytest.raises(PromptError, match="7 action token ids"):
        builder.build("x", "action_only", action_ids=np.arange(7))
    with pytest.raises(PromptError, match="instruction is empty"):
        builder.build(" ", "pretrain", motion=MOTION)
    with pytest.raises(ValueError, match="instruction"):
        PromptConfig(question="no placeholder")


def test_pad_prompts_uses_lengths_and_reports_truncation(builder):
    short = builder.build("push the cup", "pretrain", motion="stop")
    long = builder.build("push the cup", "finetune", motion=MOTION, action_ids=ACTIONS)
    padded = pad_prompts([short, long], len(long))
    assert padded.tokens.shape == (2, len(long)) and padded.tokens.dtype == np.int32
    np.testing.assert_array_equal(padded.lengths, [len(short), len(long)])
    assert padded.num_truncated == 0
    np.testing.assert_array_equal(padded.tokens[0, len(short):], QWEN.pad)
    assert not padded.loss_mask[0, len(short):].any()
    # pad == <|endoftext|>: a pad-derived attention mask would be wrong as soon as the text holds that id, so the
    # lengths are the only source of truth. They match the prompt lengths exactly.
    np.testing.assert_array_equal(padded.tokens[1], long.ids)
    with pytest.raises(PromptError, match="more than the sequence length"):
        pad_prompts([long], len(long) - 1)
    cut = pad_prompts([short, long], len(long) - 3, on_overflow="truncate")
    assert cut.num_truncated == 1 and cut.lengths[1] == len(long) - 3
    np.testing.assert_array_equal(cut.loss_mask[1], long.loss_mask[:len(long) - 3])


def test_path_must_hold_the_qwen25_layout():
    from motionvla_jax.tokens.qwen import shipped_tokenizer_dir

    # The shipped tokenizer.json is the Qwen3 layout (151669 tokens): its extras would land on the wrong ids.
    with pytest.raises(ValueError, match="expected the Qwen2.5 layout with 151665"):
        load_qwen_tokenizer(str(shipped_tokenizer_dir()))


def test_built_bpe_encodes_like_the_shipped_tokenizer_json(tokenizer):
    from tokenizers import Tokenizer

    from motionvla_jax.tokens.qwen import shipped_tokenizer_dir

    shipped = Tokenizer.from_file(str(shipped_tokenizer_dir() / "tokenizer.json"))
    texts = ["What action should the robot take to put the bowl on the plate?", "move forward,  tilt up\n\n stop",
             "数字 12345 and émigré café", "<|im_start|>user\nhi<|im_end|>\n", "  leading spaces\ttabs "]
    for text in texts:
        assert tokenizer.encode(text, add_special_tokens=False) == shipped.encode(text, add_special_tokens=False).ids
        assert tokenizer.decode(tokenizer.encode(text, add_special_tokens=False)) == text
