"""The VLA: patch insertion after token 0, target alignment, loss and accuracies, freezing, generation."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from motionvla_jax.batch import Batch
from motionvla_jax.models.generate import generate
from motionvla_jax.models.qwen2 import positions_from_valid
from motionvla_jax.models.vla import (
    VLA,
    VLAConfig,
    frozen_filter,
    insert_after_first,
    loss_fn,
    token_metrics,
)
from motionvla_jax.parallel.rules import variable_logical_axes
from motionvla_jax.train.config import OptimConfig
from motionvla_jax.train.state import trainable_predicate
from test_vision import filled_randomly

CFG = VLAConfig.preset("tiny")
P = CFG.num_patches  # 16
A0, NA = CFG.action_begin, CFG.num_action_tokens  # 256, 256


@pytest.fixture(scope="module")
def model():
    return filled_randomly(lambda: VLA(CFG, nnx.Rngs(0)))


def _batch(seed=0, lengths=(10, 7), length=10, mask=None):
    rng = np.random.default_rng(seed)
    b = len(lengths)
    tokens = rng.integers(0, A0, size=(b, length)).astype(np.int32)  # motion-like ids; tests place actions
    if mask is None:
        mask = np.zeros((b, length), bool)
        mask[:, 3:] = True
    return Batch(
        images=rng.integers(0, 256, size=(b, 28, 28, 3), dtype=np.uint8),
        tokens=tokens,
        lengths=np.asarray(lengths, np.int32),
        loss_mask=mask,
        actions=np.zeros((b, 7), np.float32),
        motion_codes=np.zeros((b, 6), np.int8),
        dataset_index=np.zeros((b,), np.int32),
    )


@nnx.jit
def _ours_and_manual(model, images, tokens, lengths):
    """Our forward next to the same forward composed by hand from the parts."""
    embeds, valid = model.prefill_embeds(images, tokens, lengths)
    text = model.llm.embed(tokens)
    fused = jnp.concatenate([model.vision.dino(images), model.vision.siglip(images)], axis=-1)
    patches = model.projector(fused)
    manual_embeds = jnp.concatenate([text[:, :1], patches, text[:, 1:]], axis=1)
    text_valid = jnp.arange(tokens.shape[1])[None] < lengths[:, None]
    manual_valid = jnp.concatenate([text_valid[:, :1], jnp.ones((tokens.shape[0], P), bool), text_valid[:, 1:]], axis=1)
    hidden, _ = model.llm(manual_embeds, positions_from_valid(manual_valid), manual_valid)
    return embeds, valid, manual_embeds, manual_valid, model(images, tokens, lengths), model.llm.logits(hidden)


def _full_logits(model, images, tokens, lengths):
    return _ours_and_manual(model, images, tokens, lengths)[4]


_jit_loss = nnx.jit(loss_fn)


def test_forward_inserts_patches_after_the_first_token(model):
    batch = _batch()
    embeds, valid, manual_embeds, manual_valid, logits, manual = _ours_and_manual(
        model, batch.images, batch.tokens, batch.lengths
    )
    assert logits.shape == (2, P + 10, CFG.llm.vocab) and logits.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(embeds), np.asarray(manual_embeds))
    np.testing.assert_array_equal(np.asarray(valid), np.asarray(manual_valid))
    np.testing.assert_allclose(np.asarray(logits), np.asarray(manual), atol=1e-5)
    assert np.asarray(valid).sum(axis=1).tolist() == [P + 10, P + 7]


def test_insert_after_first_layout():
    text = jnp.arange(2 * 4).reshape(2, 4) * 10
    patches = -jnp.arange(2 * 3).reshape(2, 3) - 1
    out = np.asarray(insert_after_first(text, patches))
    np.testing.assert_array_equal(out[0], [0, -1, -2, -3, 10, 20, 30])
    np.testing.assert_array_equal(out[1], [40, -4, -5, -6, 50, 60, 70])


def test_padding_comes_from_lengths_not_from_token_values(model):
    batch = _batch(lengths=(10, 6))
    other = np.array(batch.tokens)
    other[1, 6:] = (other[1, 6:] + 17) % CFG.llm.vocab  # change only the padding of row 1
    a = _full_logits(model, batch.images, batch.tokens, batch.lengths)
    b = _full_logits(model, batch.images, other, batch.lengths)
    np.testing.assert_allclose(np.asarray(a[1, : P + 6]), np.asarray(b[1, : P + 6]), atol=1e-6)


def test_loss_fn_uses_the_output_just_before_each_target(model):
    """Reference by hand: token t >= 1 is scored against full-sequence logits at position t + P - 1."""
    mask = np.zeros((2, 10), bool)
    mask[0, [1, 2, 5, 9]] = True
    mask[1, [0, 3, 6, 8]] = True  # position 0 has no predictor; 8 is past length 7
    batch = _batch(seed=3, lengths=(10, 7), mask=mask)
    tokens = np.array(batch.tokens)
    tokens[0, 5], tokens[1, 3] = A0 + 7, A0 + 200  # two action targets
    batch = dataclasses.replace(batch, tokens=tokens)
    loss, metrics = _jit_loss(model, batch)
    logits = np.asarray(_full_logits(model, batch.images, batch.tokens, batch.lengths), np.float64)
    nll, hits = [], {"action": [], "motion": []}
    for b, t in [(0, 1), (0, 2), (0, 5), (0, 9), (1, 3), (1, 6)]:
        row = logits[b, t + P - 1]
        logz = np.log(np.sum(np.exp(row - row.max()))) + row.max()
        nll.append(logz - row[tokens[b, t]])
        kind = "action" if A0 <= tokens[b, t] < A0 + NA else "motion"
        hits[kind].append(float(np.argmax(row) == tokens[b, t]))
    np.testing.assert_allclose(float(loss), np.mean(nll), rtol=1e-5)
    assert float(metrics["loss"]) == float(loss)
    assert int(metrics["num_action_targets"]) == 2 and int(metrics["num_motion_targets"]) == 4
    np.testing.assert_allclose(float(metrics["action_accuracy"]), np.mean(hits["action"]))
    np.testing.assert_allclose(float(metrics["motion_accuracy"]), np.mean(hits["motion"]))


def _metrics_reference(logits, targets, mask):
    """Plain loop over every (row, step): masked mean NLL and per-kind greedy accuracy."""
    nll, right = [], {"action": [0, 0], "motion": [0, 0]}
    for b in range(targets.shape[0]):
        for t in range(targets.shape[1]):
            if not mask[b, t]:
                continue
            row = logits[b, t].astype(np.float64)
            nll.append(np.log(np.exp(row - row.max()).sum()) + row.max() - row[targets[b, t]])
            kind = "action" if A0 <= targets[b, t] < A0 + NA else "motion"
            right[kind][0] += int(np.argmax(row) == targets[b, t])
            right[kind][1] += 1
    acc = {k: (c / n if n else 0.0) for k, (c, n) in right.items()}
    return np.mean(nll), acc


def test_token_metrics_match_a_per_step_loop():
    rng = np.random.default_rng(0)
    logits = rng.normal(size=(3, 6, CFG.llm.vocab)).astype(np.float32) * 3
    targets = rng.integers(0, CFG.llm.vocab, size=(3, 6)).astype(np.int32)
    targets[:, ::2] = rng.integers(A0, A0 + NA, size=(3, 3))
    logits[0, 0, targets[0, 0]] = 50.0  # a couple of correct predictions of each kind
    logits[1, 1, targets[1, 1]] = 50.0
    mask = rng.random((3, 6)) < 0.7
    mask[0, 0] = mask[1, 1] = True
    loss, metrics = token_metrics(jnp.asarray(logits), jnp.asarray(targets), jnp.asarray(mask), action_begin=A0,
                                  num_action_tokens=NA)
    ref_loss, ref_acc = _metrics_reference(logits, targets, mask)
    np.testing.assert_allclose(float(loss), ref_loss, rtol=1e-5)
    np.testing.assert_allclose(float(metrics["action_accuracy"]), ref_acc["action"], rtol=1e-6)
    np.testing.assert_allclose(float(metrics["motion_accuracy"]), ref_acc["motion"], rtol=1e-6)


def test_perfect_logits_and_masked_positions_alone_drive_the_loss():
    targets = jnp.asarray([[3, A0, A0 + NA - 1, 7], [A0 + 5, 9, 2, A0 + 1]], jnp.int32)
    mask = jnp.asarray([[True, True, True, False], [True, False, True, True]])
    perfect = jax.nn.one_hot(targets, CFG.llm.vocab) * 100.0
    loss, metrics = token_metrics(perfect, targets, mask, action_begin=A0, num_action_tokens=NA)
    assert float(loss) < 1e-6
    assert float(metrics["action_accuracy"]) == 1.0 and float(metrics["motion_accuracy"]) == 1.0
    assert int(metrics["num_action_targets"]) == 4 and int(metrics["num_motion_targets"]) == 2
    # scrambling the unmasked positions changes nothing; breaking a masked one does
    noise = jax.random.normal(jax.random.key(0), perfect.shape) * 10
    scrambled = jnp.where(mask[..., None], perfect, noise)
    assert float(token_metrics(scrambled, targets, mask, action_begin=A0, num_action_tokens=NA)[0]) < 1e-6
    broken = perfect.at[0, 1].set(noise[0, 1])
    loss_b, metrics_b = token_metrics(broken, targets, mask, action_begin=A0, num_action_tokens=NA)
    assert float(loss_b) > 1.0 and float(metrics_b["action_accuracy"]) == 0.75
    empty = token_metrics(perfect, targets, jnp.zeros_like(mask), action_begin=A0, num_action_tokens=NA)[1]
    assert float(empty["loss"]) == 0.0 and float(empty["action_accuracy"]) == 0.0


def test_freeze_vision_filters_and_gradients_under_bf16_compute(model):
    frozen_cfg = CFG.replace(freeze="vision").with_precision(dtype="bfloat16", param_dtype="float32")
    assert frozen_cfg.llm.dtype == frozen_cfg.dino.dtype == frozen_cfg.siglip.dtype == "bfloat16"
    vla = filled_randomly(lambda: VLA(frozen_cfg, nnx.Rngs(0)))  # the same weights as `model`
    trainable = nnx.state(vla, trainable_predicate(frozen_cfg, OptimConfig()))
    frozen = nnx.state(vla, frozen_filter(frozen_cfg))
    paths = lambda s: {p[0] for p, _ in nnx.to_flat_state(s)}  # noqa: E731
    assert paths(trainable) == {"projector", "llm"} and paths(frozen) == {"vision"}
    everything = len(nnx.to_flat_state(nnx.state(vla, nnx.Param)))
    assert len(nnx.to_flat_state(trainable)) + len(nnx.to_flat_state(frozen)) == everything
    assert len(nnx.to_flat_state(nnx.state(vla, trainable_predicate(CFG, OptimConfig())))) == everything
    assert len(nnx.to_flat_state(nnx.state(vla, frozen_filter(CFG)))) == 0
    # fp32 master weights, bf16 compute; the frozen towers pass no gradient into the projector's input
    assert {x.dtype for x in jax.tree.leaves(nnx.state(vla, nnx.Param))} == {jnp.dtype("float32")}
    batch = _batch(seed=4)

    @nnx.jit
    def loss_and_patch_grads(m):
        loss, metrics = loss_fn(m, batch)
        grads = nnx.grad(lambda mm: jnp.mean(mm.embed_images(batch.images).astype(jnp.float32) ** 2))(m)
        return loss, metrics, grads

    loss, metrics, grads = loss_and_patch_grads(vla)
    ref = float(_jit_loss(model, batch)[0])  # same init seed, fp32 compute
    assert np.isfinite(float(loss)) and abs(float(loss) - ref) < 0.05 * ref
    # The loss of near-flat random logits is close to log(V) whatever the model does: compare the logits themselves.
    logits = nnx.jit(lambda m: m.target_logits(batch.images, batch.tokens, batch.lengths))
    bf16, fp32 = np.asarray(logits(vla)), np.asarray(logits(model))
    assert np.abs(fp32).max() > 0.1 and np.abs(bf16 - fp32).max() < 0.05 * np.abs(fp32).max()
    assert metrics["action_accuracy"].dtype == jnp.float32
    vision_grads = jax.tree.leaves(nnx.state(grads, nnx.PathContains("vision")))
    projector_grads = jax.tree.leaves(nnx.state(grads, nnx.PathContains("projector")))
    assert {x.dtype for x in projector_grads} == {jnp.dtype("float32")}
    assert all(float(jnp.abs(g).max()) == 0.0 for g in vision_grads)  # stop_gradient under freeze="vision"
    assert all(float(jnp.abs(g).max()) > 0.0 for g in projector_grads)


def test_every_parameter_carries_logical_axes(model):
    for path, var in nnx.to_flat_state(nnx.state(model, nnx.Param)):
        axes = variable_logical_axes(var)
        assert axes is not None and len(axes) == var.get_value().ndim, path


def test_generation_from_prefill_embeds_stays_in_the_action_ids(model):
    batch = _batch(seed=5, lengths=(9, 5))
    embeds, valid, _, _, full, _ = _ours_and_manual(model, batch.images, batch.tokens, batch.lengths)
    allowed = np.zeros(CFG.llm.vocab, bool)
    allowed[A0 : A0 + NA] = True
    out = generate(model.llm, embeds, valid, max_new_tokens=3, allowed=allowed, return_logits=True)
    tokens = np.asarray(out.tokens)
    assert tokens.shape == (2, 3) and ((tokens >= A0) & (tokens < A0 + NA)).all()
    # the first generated token is the argmax (over action ids) of the full forward at each row's last token
    full = np.asarray(full)
    for b, n in enumerate((9, 5)):
        assert tokens[b, 0] == A0 + np.argmax(full[b, P + n - 1, A0 : A0 + NA])


def test_config_presets_validation_and_round_trip():
    assert VLAConfig.from_dict(json.loads(json.dumps(CFG.to_dict()))) == CFG
    remat = CFG.with_precision(dtype="float32", remat="dots")
    assert (remat.llm.remat, remat.dino.remat, remat.siglip.remat) == ("dots",) * 3
    full = VLAConfig.preset("0.5b")
    assert (full.num_patches, full.vision_width, full.llm.hidden) == (256, 2176, 896)
    assert (full.action_begin, full.num_action_tokens) == (151665, 256)
    assert full.action_begin + full.num_action_tokens <= full.llm.vocab
    assert VLAConfig.preset("3b").llm.hidden == 2048
    with pytest.raises(ValueError, match=r"action ids \[400, 656\) do not fit the LLM vocabulary of 512"):
        CFG.replace(action_begin=400)
    with pytest.raises(ValueError, match="freeze"):
        CFG.replace(freeze="llm")
    with pytest.raises(ValueError, match="one image size and patch grid"):
        CFG.replace(siglip=CFG.siglip.replace(image_size=35))
    with pytest.raises(ValueError, match="unknown VLA preset"):
        VLAConfig.preset("7b")
    with pytest.raises(ValueError, match="unknown fields"):
        VLAConfig.from_dict({**CFG.to_dict(), "lora": 8})


def test_mismatched_inputs_are_refused(model):
    batch = _batch()
    with pytest.raises(ValueError, match="lengths"):
        model.prefill_embeds(batch.images, batch.tokens, batch.lengths[:1])
    with pytest.raises(ValueError, match="images batch 1 differs from tokens batch 2"):
        model.prefill_embeds(batch.images[:1], batch.tokens, batch.lengths)
    with pytest.raises(ValueError, match=r"lengths\[1\] = 0 is outside \[1, 10\]"):
        model.prefill_embeds(batch.images, batch.tokens, np.array([10, 0], np.int32))
    with pytest.raises(ValueError, match=r"lengths\[0\] = 11 is outside \[1, 10\]"):
        model.prefill_embeds(batch.images, batch.tokens, np.array([11, 3], np.int32))


def test_gathered_target_loss_equals_the_full_loss_and_counts_what_does_not_fit(model):
    mask = np.zeros((2, 10), bool)
    mask[0, [1, 2, 5, 9]] = True  # 4 targets
    mask[1, [0, 3, 6, 8]] = True  # 0 has no predictor and 8 is past length 7: 2 targets
    batch = _batch(seed=3, lengths=(10, 7), mask=mask)
    tokens = np.array(batch.tokens)
    tokens[0, 5], tokens[1, 3] = A0 + 7, A0 + 200
    batch = dataclasses.replace(batch, tokens=tokens)
    full_loss, full = _jit_loss(model, batch)
    assert int(full["dropped_targets"]) == 0
    gathered = nnx.jit(loss_fn, static_argnames="max_targets")
    for k in (4, 6, 12):  # as many as the fullest row, more, more than L - 1 positions
        loss, metrics = gathered(model, batch, max_targets=k)
        np.testing.assert_allclose(float(loss), float(full_loss), rtol=1e-6, atol=1e-6)
        assert set(metrics) == set(full)
        for name in full:
            np.testing.assert_allclose(float(metrics[name]), float(full[name]), rtol=1e-6, atol=1e-6, err_msg=name)
    # 2 targets per row: row 0 loses its last two (5 and 9), row 1 keeps both; the loss is that of the kept ones
    loss, metrics = gathered(model, batch, max_targets=2)
    assert int(metrics["dropped_targets"]) == 2
    assert int(metrics["num_action_targets"]) == 1 and int(metrics["num_motion_targets"]) == 3
    kept = np.zeros((2, 10), bool)
    kept[0, [1, 2]] = kept[1, [3, 6]] = True
    ref_loss, ref = _jit_loss(model, dataclasses.replace(batch, loss_mask=kept))
    np.testing.assert_allclose(float(loss), float(ref_loss), rtol=1e-6)
    np.testing.assert_allclose(float(metrics["action_accuracy"]), float(ref["action_accuracy"]))
    with pytest.raises(ValueError, match="max_targets must be a positive int"):
        loss_fn(model, batch, max_targets=0)
