"""Cached generation against uncached full forward passes, constrained and sampled decoding, eos handling."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from motionvla_jax.models.generate import GenerateInputError, generate
from motionvla_jax.models.qwen2 import Qwen2, QwenConfig, positions_from_valid

VOCAB = 128


@pytest.fixture(scope="module")
def model():
    cfg = QwenConfig.preset("tiny", vocab=VOCAB)
    graphdef, state = nnx.split(Qwen2(cfg, rngs=nnx.Rngs(0)))
    # larger random weights than the init so greedy tokens vary from step to step
    noise = jax.tree.map(lambda x: 0.3 * jax.random.normal(jax.random.key(7), x.shape), state)
    return nnx.merge(graphdef, jax.tree.map(jnp.add, state, noise))


STEPS = 6
LENGTHS = [9, 6, 3]  # every test uses this batch shape and step count, so compiled programs are shared


def _prompt(model, *, prefix=2):
    """Right-padded prompts: ``prefix`` free embedding rows (an image stand-in) then token embeddings."""
    rng = np.random.default_rng(0)
    length = max(LENGTHS)
    tokens = jnp.asarray(rng.integers(0, VOCAB, (len(LENGTHS), length - prefix)), jnp.int32)
    image = jnp.asarray(rng.normal(size=(len(LENGTHS), prefix, model.cfg.hidden)), jnp.float32)
    embeds = jnp.concatenate([image, model.embed(tokens)], axis=1)
    valid = jnp.asarray(np.arange(length)[None] < np.array(LENGTHS)[:, None])
    return embeds, valid


@jax.jit
def _uncached_logits(model, embeds, valid):
    hidden, _ = model(embeds, positions_from_valid(valid), valid)
    return model.logits(hidden)


def _full_forward_logits(model, embeds, valid, tokens):
    """Per row, the unpadded prompt followed by the generated tokens, through one uncached pass."""
    rows = []
    for b in range(embeds.shape[0]):
        n = int(valid[b].sum())
        rows.append((n, jnp.concatenate([embeds[b, :n], model.embed(tokens[b][None])[0]], axis=0)))
    width = max(len(r) for _, r in rows)
    seqs = jnp.stack([jnp.pad(r, ((0, width - len(r)), (0, 0))) for _, r in rows])
    valid_seq = jnp.asarray([[t < len(r) for t in range(width)] for _, r in rows])
    logits = _uncached_logits(model, seqs, valid_seq)
    return jnp.stack([logits[b, n - 1 : n - 1 + tokens.shape[1]] for b, (n, _) in enumerate(rows)])


def test_cached_decoding_equals_full_forward(model):
    embeds, valid = _prompt(model)
    out = generate(model, embeds, valid, max_new_tokens=STEPS, return_logits=True)
    assert out.tokens.shape == (3, STEPS) and out.logits.shape == (3, STEPS, VOCAB)
    reference = _full_forward_logits(model, embeds, valid, out.tokens)
    np.testing.assert_allclose(np.asarray(out.logits), np.asarray(reference), atol=1e-4)
    np.testing.assert_array_equal(np.asarray(out.tokens), np.asarray(jnp.argmax(reference, axis=-1)))
    assert len(set(np.asarray(out.tokens).ravel().tolist())) > 2


def test_allowed_mask_constrains_every_step(model):
    embeds, valid = _prompt(model)
    allowed = np.zeros((STEPS, VOCAB), bool)
    allowed[:, 100:104] = True
    allowed[2] = False
    allowed[2, 7] = True  # step 2 may only emit id 7
    out = generate(model, embeds, valid, max_new_tokens=STEPS, allowed=allowed, return_logits=True)
    tokens = np.asarray(out.tokens)
    assert tokens[:, 2].tolist() == [7, 7, 7]
    assert np.all((tokens[:, [0, 1, 3, 4, 5]] >= 100) & (tokens[:, [0, 1, 3, 4, 5]] < 104))
    # greedy within the allowed set: the best allowed logit at each step
    logits = np.where(allowed[None], np.asarray(out.logits), -np.inf)
    np.testing.assert_array_equal(tokens, logits.argmax(-1))


def test_sampling_is_keyed_and_respects_the_mask(model):
    embeds, valid = _prompt(model)
    shared = np.zeros(VOCAB, bool)
    shared[40:72] = True
    run = lambda seed: np.asarray(  # noqa: E731
        generate(model, embeds, valid, max_new_tokens=STEPS, temperature=5.0, key=jax.random.key(seed),
                 allowed=shared).tokens
    )
    first, again, other = run(0), run(0), run(1)
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first, other)
    assert np.all((first >= 40) & (first < 72)) and np.all((other >= 40) & (other < 72))
    assert len(set(first.ravel().tolist())) > 4  # hot sampling, not the greedy path


def test_eos_repeats_and_counts(model):
    embeds, valid = _prompt(model)
    free = np.asarray(generate(model, embeds, valid, max_new_tokens=STEPS, return_logits=True).tokens)
    eos = int(free[0, 2])  # row 0 emits it at step 2 when decoding freely
    assert eos not in free[0, :2]
    out = generate(model, embeds, valid, max_new_tokens=STEPS, eos_id=eos, return_logits=True)
    tokens, counts = np.asarray(out.tokens), np.asarray(out.num_tokens)
    for b in range(3):
        expected, stopped = [], False
        for t in range(STEPS):
            expected.append(eos if stopped else int(free[b, t]))
            stopped = stopped or expected[-1] == eos
        assert tokens[b].tolist() == expected
        assert counts[b] == (expected.index(eos) + 1 if eos in expected else STEPS)
    assert counts[0] == 3


def test_bad_arguments_are_reported(model):
    embeds, valid = _prompt(model)
    with pytest.raises(GenerateInputError, match="PRNG key"):
        generate(model, embeds, valid, max_new_tokens=2, temperature=1.0)
    with pytest.raises(GenerateInputError, match="cache_size"):
        generate(model, embeds, valid, max_new_tokens=4, cache_size=9)
    with pytest.raises(GenerateInputError, match="no allowed token"):
        generate(model, embeds, valid, max_new_tokens=2, allowed=np.zeros(VOCAB, bool))
    with pytest.raises(GenerateInputError, match="allowed mask"):
        generate(model, embeds, valid, max_new_tokens=2, allowed=np.ones(VOCAB + 1, bool))
    gap = np.array(valid, bool).copy()
    gap[0, 1] = False  # a hole inside the prompt: the last-slot read would be wrong
    with pytest.raises(GenerateInputError, match="valid row 0 is not right-padded"):
        generate(model, embeds, gap, max_new_tokens=2)
    empty = np.array(valid, bool).copy()
    empty[1] = False
    with pytest.raises(GenerateInputError, match="valid row 1"):
        generate(model, embeds, empty, max_new_tokens=2)
