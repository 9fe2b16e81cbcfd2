"""The motion grammar from the real tokenizer, and FSM-constrained decoding against a plain per-step reference."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from test_policy import random_module

from motionvla_jax.models.generate import GenerateInputError, TokenFSM, candidate_logits, generate
from motionvla_jax.models.qwen2 import Qwen2, QwenConfig, positions_from_valid
from motionvla_jax.motion.text import text_to_code
from motionvla_jax.policy.grammar import GrammarError, build_grammar, check_motion_text, motion_texts, walk
from motionvla_jax.tokens import QWEN, PromptBuilder, load_qwen_tokenizer

VOCAB = 96


@pytest.fixture(scope="module")
def builder():
    return PromptBuilder(load_qwen_tokenizer())


@pytest.fixture(scope="module")
def grammar(builder):
    return build_grammar(builder)


def test_every_motion_phrase_and_seven_actions_reach_the_final_state(builder, grammar):
    texts = motion_texts()
    assert len(texts) == 729 and len(set(texts)) == 729
    assert all(np.array_equal(text_to_code(t), text_to_code(t)) for t in texts[:3])
    tail = list(grammar.tail_ids)
    assert tail == builder.newline.tolist() + builder.headers["assistant"].tolist()
    actions = [QWEN.action_begin, QWEN.action_begin + 255, QWEN.action_begin + 7, QWEN.action_begin + 100,
               QWEN.action_begin, QWEN.action_begin + 1, QWEN.action_begin + 2]
    for text in texts:
        ids = builder.tokenizer.encode(text, add_special_tokens=False) + [QWEN.im_end] + tail + actions
        assert walk(grammar, ids, grammar.motion_start) == grammar.final_state
        motion, parsed = grammar.parse(ids, start="motion")
        assert motion == text and parsed.tolist() == actions
    # The training prompt holds exactly these ids between the motion header and <|im_end|>.
    prompt = builder.build("pick it up", "finetune", motion=texts[5], action_ids=np.asarray(actions))
    start = len(builder.for_inference("pick it up"))
    assert walk(grammar, prompt.ids[start:-2], grammar.motion_start) == grammar.final_state
    assert grammar.max_new_tokens("action") == 7
    longest = max(len(builder.tokenizer.encode(t, add_special_tokens=False)) for t in texts)
    assert grammar.max_new_tokens("motion") == longest + 1 + len(tail) + 7


def test_grammar_rejects_what_the_labeler_never_writes(builder, grammar):
    enc = lambda text: builder.tokenizer.encode(text, add_special_tokens=False)  # noqa: E731
    with pytest.raises(GrammarError, match="not allowed"):
        walk(grammar, enc("move forward backward") + [QWEN.im_end], 0)
    with pytest.raises(GrammarError, match="not allowed"):  # an action id where the header belongs
        walk(grammar, enc("stop") + [QWEN.im_end, QWEN.action_begin], 0)
    with pytest.raises(GrammarError, match="not allowed"):  # an 8th action id
        walk(grammar, [QWEN.action_begin] * 8, grammar.action_start)
    with pytest.raises(GrammarError, match="not allowed"):  # a plain text id at an action position
        walk(grammar, [enc("stop")[0]], grammar.action_start)
    assert check_motion_text("move forward, close gripper") == "move forward, close gripper"
    for bad in ("move forwards", "close gripper, move up", " stop", ""):
        with pytest.raises(GrammarError, match="motion"):
            check_motion_text(bad)
    motion_only = build_grammar(builder, with_actions=False)
    assert motion_only.action_start is None
    assert walk(motion_only, enc("stop") + [QWEN.im_end], 0) == motion_only.final_state
    assert motion_only.parse(enc("stop") + [QWEN.im_end], start="motion") == ("stop", None)


@pytest.fixture(scope="module")
def model():
    cfg = QwenConfig.preset("tiny", vocab=VOCAB)
    return random_module(lambda: Qwen2(cfg, rngs=nnx.Rngs(0)), seed=3)


def _toy_fsm(with_13=True):
    """0 -(10|11|12)-> 1 -(20)-> 4 -(21)-> 2 -(30..39)-> 3 (final); 0 -(13)-> 2. States 1 and 4 are a forced
    chain of length 2 (fed in one call when every live row is at its start)."""
    vocab = np.array([10, 11, 12, 13, 20, 21] + list(range(30, 40)), np.int32)
    col = {int(t): j for j, t in enumerate(vocab)}
    allowed = np.zeros((5, len(vocab)), bool)
    nxt = np.full((5, len(vocab)), 3, np.int32)
    for state, token, target in [(0, 10, 1), (0, 11, 1), (0, 12, 1), (0, 13, 2), (1, 20, 4), (4, 21, 2)]:
        if (state, token) != (0, 13) or with_13:
            allowed[state, col[token]], nxt[state, col[token]] = True, target
    for token in range(30, 40):
        allowed[2, col[token]], nxt[2, col[token]] = True, 3
    allowed[3, 0] = True
    final = np.array([False, False, False, True, False])
    return vocab, allowed, nxt, final


def _prompts(model, lengths=(7, 4, 2)):
    rng = np.random.default_rng(1)
    tokens = jnp.asarray(rng.integers(0, VOCAB, (len(lengths), max(lengths))), jnp.int32)
    valid = jnp.asarray(np.arange(max(lengths))[None] < np.array(lengths)[:, None])
    return model.embed(tokens), valid


@jax.jit
def _last_logits(model, seq, n):
    """Uncached forward of one right-padded row; the logits at its last valid slot ``n - 1``."""
    valid = (jnp.arange(seq.shape[0]) < n)[None]
    hidden, _ = model(seq[None], positions_from_valid(valid), valid)
    return model.logits(hidden)[0, n - 1]


def _reference(model, embeds, valid, tables, start, width=16):
    """Per row: uncached full forward each step, argmax over the state's allowed ids, walk the table.
    Returns (ids per row, full logits per row and step)."""
    vocab, allowed, nxt, final = tables
    out, all_logits = [], []
    for b in range(embeds.shape[0]):
        n = int(valid[b].sum())
        seq = jnp.zeros((width, embeds.shape[2])).at[:n].set(embeds[b, :n])
        state, ids, row_logits = int(start[b]), [], []
        while not final[state]:
            logits = np.asarray(_last_logits(model, seq, n))
            row_logits.append(logits)
            j = int(np.argmax(np.where(allowed[state], logits[vocab], -np.inf)))
            ids.append(int(vocab[j]))
            state = int(nxt[state, j])
            seq = seq.at[n].set(model.embed(jnp.asarray([[vocab[j]]]))[0, 0])
            n += 1
        out.append(ids)
        all_logits.append(np.stack(row_logits))
    return out, all_logits


@pytest.mark.parametrize("with_13", [True, False])
def test_fsm_decoding_equals_the_per_step_reference(model, with_13):
    """Tokens and logits equal a plain per-step reference; without id 13 every row that starts at state 0 reaches
    the forced chain together, so the chain is fed in one call (the other case mixes rows, one token a step)."""
    embeds, valid = _prompts(model)
    tables = _toy_fsm(with_13)
    fsm = TokenFSM.from_numpy(*tables)
    assert fsm.chain_tokens.shape == (5, 2) and np.asarray(fsm.chain_tokens)[1].tolist() == [20, 21]
    start = np.array([0, 2, 0], np.int32)  # row 1 starts mid-machine (like a motion override)
    out = generate(model, embeds, valid, max_new_tokens=6, fsm=fsm, start_states=start, return_logits=True)
    expected, expected_logits = _reference(model, embeds, valid, tables, start)
    tokens, counts = np.asarray(out.tokens), np.asarray(out.num_tokens)
    for b, ids in enumerate(expected):
        assert counts[b] == len(ids) and tokens[b, : len(ids)].tolist() == ids
        assert np.all(tokens[b, len(ids):] == -1)
        np.testing.assert_allclose(np.asarray(out.logits)[b, : len(ids)], expected_logits[b], atol=1e-4)
    assert np.asarray(out.finished).all() and counts[1] == 1
    if not with_13:
        assert tokens[0, 1:3].tolist() == [20, 21] and tokens[2, 1:3].tolist() == [20, 21]
    fast = generate(model, embeds, valid, max_new_tokens=6, fsm=fsm, start_states=start)  # sub-vocab scoring
    np.testing.assert_array_equal(np.asarray(fast.tokens), tokens)


def test_candidate_logits_equal_full_logits_tied_and_untied(model):
    hidden = jax.random.normal(jax.random.key(0), (3, model.cfg.hidden))
    ids = jnp.asarray([5, 0, 95, 17], jnp.int32)
    full = np.asarray(model.logits(hidden[:, None]))[:, 0]
    np.testing.assert_allclose(np.asarray(candidate_logits(model, hidden, ids)), full[:, np.asarray(ids)],
                               rtol=1e-6, atol=1e-5)
    untied = random_module(lambda: Qwen2(model.cfg.replace(tie_embeddings=False), rngs=nnx.Rngs(1)), seed=1)
    full = np.asarray(untied.logits(hidden[:, None]))[:, 0]
    np.testing.assert_allclose(np.asarray(candidate_logits(untied, hidden, ids)), full[:, np.asarray(ids)], atol=1e-6)


def test_sampling_follows_the_machine_and_bad_tables_are_refused(model):
    embeds, valid = _prompts(model)
    tables = _toy_fsm()
    fsm = TokenFSM.from_numpy(*tables)
    vocab, allowed, nxt, final = tables
    seen = set()
    for seed in range(4):
        out = generate(model, embeds, valid, max_new_tokens=6, fsm=fsm, temperature=5.0, key=jax.random.key(seed))
        for row, count in zip(np.asarray(out.tokens), np.asarray(out.num_tokens)):
            state = 0
            for token in row[:count]:
                j = int(np.flatnonzero(vocab == token)[0])
                assert allowed[state, j]
                state = int(nxt[state, j])
            assert final[state]
            seen.add(tuple(row[:count].tolist()))
    assert len(seen) > 3
    with pytest.raises(GenerateInputError, match="allows no token"):
        TokenFSM.from_numpy(vocab, np.zeros_like(allowed), nxt, final)
    with pytest.raises(GenerateInputError, match="final state"):
        generate(model, embeds, valid, max_new_tokens=6, fsm=fsm, start_states=np.array([0, 3, 0]))
    with pytest.raises(GenerateInputError, match="only one"):
        generate(model, embeds, valid, max_new_tokens=6, fsm=fsm, eos_id=3)


def test_a_forced_run_into_the_final_state_stops_there():
    """A run of forced ids that ends in the final state is not taken as a chain (no id is chosen past the end)."""
    import jax.numpy as jnp
    import numpy as np
    from flax import nnx

    from motionvla_jax.models.generate import TokenFSM, generate
    from motionvla_jax.models.qwen2 import Qwen2, QwenConfig

    vocab = np.array([5, 7, 8])
    allowed = np.zeros((4, 3), bool)
    next_state = np.zeros((4, 3), np.int32)
    allowed[0, 0], next_state[0, 0] = True, 1  # 5 -> state 1 (not forced: the start)
    allowed[1, 1], next_state[1, 1] = True, 2  # 7 forced
    allowed[2, 2], next_state[2, 2] = True, 3  # 8 forced -> final
    allowed[0, 1], next_state[0, 1] = True, 3
    final = np.array([False, False, False, True])
    fsm = TokenFSM.from_numpy(vocab, allowed, next_state, final, chain_width=2)
    model = Qwen2(QwenConfig.preset("tiny"), rngs=nnx.Rngs(0))
    embeds = model.embed(jnp.array([[1, 2, 3]]))
    # From state 1 the run 7, 8 is forced and ends in the final state.
    out = generate(model, embeds, jnp.ones((1, 3), bool), max_new_tokens=8, fsm=fsm, start_states=np.array([1]))
    tokens = np.asarray(out.tokens)[0]
    n = int(np.asarray(out.num_tokens)[0])
    assert bool(np.asarray(out.finished)[0])
    assert tokens[:n].tolist() == [7, 8] and (tokens[n:] == -1).all(), tokens
