"""Qwen2 building blocks against plain references, presets against published sizes, remat and bf16 options."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from flax import nnx

from motionvla_jax.models.layers import Embed, LayerNorm, Linear, RMSNorm, gelu_exact
from motionvla_jax.models.qwen2 import (
    QWEN_PRESETS,
    Qwen2,
    QwenConfig,
    apply_rope,
    causal_attention,
    count_params,
    count_params_exact,
    grouped_attention,
    positions_from_valid,
    rope_tables,
)

PUBLISHED_PARAMS = {"0.5b": 494_032_768, "1.5b": 1_543_714_304, "3b": 3_085_938_688}


@pytest.mark.parametrize("name", sorted(PUBLISHED_PARAMS))
def test_preset_param_count_matches_published(name):
    assert count_params(QWEN_PRESETS[name]) == PUBLISHED_PARAMS[name]


def test_param_count_is_linear_in_depth_and_counts_an_untied_head():
    tiny = QWEN_PRESETS["tiny"]
    per_layer = count_params(tiny.replace(layers=2)) - count_params(tiny.replace(layers=1))
    assert count_params(tiny.replace(layers=5)) == count_params(tiny.replace(layers=1)) + 4 * per_layer
    assert per_layer == 2 * 64 + 64 * (64 + 32 + 32) + (64 + 32 + 32) + 64 * 64 + 3 * 64 * 128  # norms, qkv+bias, o, mlp
    untied = count_params_exact(tiny.replace(tie_embeddings=False))
    assert untied == count_params(tiny) + tiny.vocab * tiny.hidden


def test_presets_hold_the_published_shapes():
    assert dataclasses.astuple(QWEN_PRESETS["1.5b"])[:7] == (1536, 28, 12, 2, 128, 8960, 151936)
    assert all(QWEN_PRESETS[n].tie_embeddings and QWEN_PRESETS[n].rope_theta == 1e6 for n in PUBLISHED_PARAMS)
    assert QwenConfig.preset("0.5b", remat="full").remat == "full"


@pytest.mark.parametrize(
    "changes,msg",
    [({"heads": 3}, "multiple of kv_heads"), ({"head_dim": 15}, "even"), ({"dtype": "int8"}, "dtype"),
     ({"remat": "some"}, "remat"), ({"layers": 0}, "positive int"), ({"eps": 0.0}, "positive")],
)
def test_config_validation(changes, msg):
    with pytest.raises(ValueError, match=msg):
        QwenConfig.preset("tiny", **changes)
    with pytest.raises(ValueError, match="unknown Qwen preset"):
        QwenConfig.preset("7b")


def _loop_attention(q, k, v, mask):
    """Per batch row, query, head: softmax over visible keys of the shared KV head."""
    b, length, heads, dim = q.shape
    kv_heads = k.shape[2]
    out = np.zeros_like(q)
    for bi in range(b):
        for t in range(length):
            for h in range(heads):
                kh = h // (heads // kv_heads)
                scores = np.array([q[bi, t, h] @ k[bi, s, kh] / np.sqrt(dim) for s in range(k.shape[1])])
                scores = np.where(mask[bi, t], scores, -np.inf)
                w = np.exp(scores - scores.max())
                w /= w.sum()
                out[bi, t, h] = w @ v[bi, :, kh]
    return out


def test_grouped_attention_matches_loop_reference():
    rng = np.random.default_rng(0)
    q, k, v = (rng.normal(size=s).astype(np.float32) for s in [(2, 5, 6, 4), (2, 7, 3, 4), (2, 7, 3, 4)])
    mask = rng.random((2, 5, 7)) < 0.6
    mask[:, :, 0] = True
    got = grouped_attention(jnp.asarray(q), jnp.asarray(k), jnp.asarray(v), jnp.asarray(mask))
    np.testing.assert_allclose(np.asarray(got), _loop_attention(q, k, v, mask), atol=1e-5)


def test_causal_attention_skipping_later_keys_matches_loop_reference():
    # 11 queries in blocks of 4 (a short last block), right padding in row 1, one all-padding row.
    rng = np.random.default_rng(2)
    q, k, v = (rng.normal(size=s).astype(np.float32) for s in [(3, 11, 4, 8), (3, 11, 2, 8), (3, 11, 2, 8)])
    valid = np.ones((3, 11), bool)
    valid[1, 7:] = False
    valid[2, :] = False
    slots = np.arange(11)
    mask = (slots[None, :] <= slots[:, None])[None] & valid[:, None, :]
    got = np.asarray(causal_attention(jnp.asarray(q), jnp.asarray(k), jnp.asarray(v), jnp.asarray(mask), block=4))
    full = np.asarray(grouped_attention(jnp.asarray(q), jnp.asarray(k), jnp.asarray(v), jnp.asarray(mask)))
    np.testing.assert_allclose(got[:2], _loop_attention(q[:2], k[:2], v[:2], mask[:2]), atol=1e-5)
    # An all-padding row sees no key; its (never read) output only has to stay finite.
    assert np.isfinite(got[2]).all()
    np.testing.assert_allclose(got[:2], full[:2], atol=1e-6)


def test_rope_matches_per_pair_rotation():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(2, 3, 2, 8)).astype(np.float32)
    positions = np.array([[0, 1, 5], [7, 2, 100]], np.int32)
    cos, sin = rope_tables(jnp.asarray(positions), 8, 1e6)
    got = np.asarray(apply_rope(jnp.asarray(x), cos, sin))
    want = np.empty_like(x)
    for b in range(2):
        for t in range(3):
            for i in range(4):  # dims i and i + 4 form one rotating pair (split halves)
                angle = positions[b, t] / (1e6 ** (2 * i / 8))
                c, s = np.cos(angle), np.sin(angle)
                a, bb = x[b, t, :, i], x[b, t, :, i + 4]
                want[b, t, :, i], want[b, t, :, i + 4] = a * c - bb * s, bb * c + a * s
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_positions_from_valid_counts_real_tokens():
    valid = jnp.array([[1, 1, 1, 0], [1, 0, 0, 0]], bool)
    assert positions_from_valid(valid).tolist() == [[0, 1, 2, 2], [0, 0, 0, 0]]


def test_layers_match_torch_on_the_same_weights():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(3, 5, 16)).astype(np.float32)
    xt = torch.from_numpy(x)
    lin = Linear(16, 8, axes=("embed", "mlp"), rngs=nnx.Rngs(0))
    tl = torch.nn.Linear(16, 8)
    with torch.no_grad():
        tl.weight.copy_(torch.from_numpy(np.array(lin.kernel[...]).T))
        tl.bias.copy_(torch.from_numpy(rng.normal(size=8).astype(np.float32)))
    lin.bias[...] = jnp.asarray(tl.bias.detach().numpy())
    np.testing.assert_allclose(np.asarray(lin(jnp.asarray(x))), tl(xt).detach().numpy(), atol=1e-5)

    ln = LayerNorm(16, eps=1e-6, rngs=nnx.Rngs(0))
    ln.scale[...] = jnp.asarray(rng.normal(size=16).astype(np.float32))
    ln.bias[...] = jnp.asarray(rng.normal(size=16).astype(np.float32))
    tln = torch.nn.LayerNorm(16, eps=1e-6)
    with torch.no_grad():
        tln.weight.copy_(torch.from_numpy(np.array(ln.scale[...])))
        tln.bias.copy_(torch.from_numpy(np.array(ln.bias[...])))
    np.testing.assert_allclose(np.asarray(ln(jnp.asarray(x))), tln(xt).detach().numpy(), atol=1e-5)

    rms = RMSNorm(16, eps=1e-6, rngs=nnx.Rngs(0))
    rms.scale[...] = jnp.asarray(rng.normal(size=16).astype(np.float32))
    trms = torch.nn.RMSNorm(16, eps=1e-6)
    with torch.no_grad():
        trms.weight.copy_(torch.from_numpy(np.array(rms.scale[...])))
    np.testing.assert_allclose(np.asarray(rms(jnp.asarray(x))), trms(xt).detach().numpy(), atol=1e-5)

    np.testing.assert_allclose(
        np.asarray(gelu_exact(jnp.asarray(x))), torch.nn.GELU()(xt).numpy(), atol=1e-6
    )
    emb = Embed(10, 16, rngs=nnx.Rngs(0))
    temb = torch.nn.Embedding(10, 16)
    with torch.no_grad():
        temb.weight.copy_(torch.from_numpy(np.array(emb.embedding[...])))
    ids = np.array([[1, 9, 0]])
    np.testing.assert_allclose(np.asarray(emb(jnp.asarray(ids))), temb(torch.from_numpy(ids)).detach().numpy())
    np.testing.assert_allclose(
        np.asarray(emb.attend(jnp.asarray(x))), (xt @ temb.weight.T).detach().numpy(), atol=1e-5
    )


def _loss_and_grads(cfg, tokens, valid):
    graphdef, state = nnx.split(Qwen2(cfg, rngs=nnx.Rngs(0)))

    def loss_fn(state):
        m = nnx.merge(graphdef, state)
        hidden, _ = m(m.embed(tokens), positions_from_valid(valid), valid)
        return jnp.mean(m.logits(hidden) ** 2)

    return jax.jit(jax.value_and_grad(loss_fn))(state)


def test_remat_keeps_loss_and_grads():
    small = dict(layers=1, vocab=64)
    tokens = jnp.asarray(np.random.default_rng(3).integers(0, 64, (2, 8)), jnp.int32)
    valid = jnp.ones((2, 8), bool)
    base_loss, base_grads = _loss_and_grads(QwenConfig.preset("tiny", **small), tokens, valid)
    for policy in ("full", "dots"):
        loss, grads = _loss_and_grads(QwenConfig.preset("tiny", remat=policy, **small), tokens, valid)
        np.testing.assert_allclose(float(loss), float(base_loss), rtol=1e-6)
        for a, b in zip(jax.tree.leaves(grads), jax.tree.leaves(base_grads)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-7, rtol=1e-5)


def test_bf16_compute_keeps_fp32_master_weights():
    cfg = QwenConfig.preset("tiny", dtype="bfloat16")
    model = Qwen2(cfg, rngs=nnx.Rngs(0))
    ref = Qwen2(QwenConfig.preset("tiny"), rngs=nnx.Rngs(0))
    assert {leaf.dtype for leaf in jax.tree.leaves(nnx.state(model, nnx.Param))} == {jnp.dtype("float32")}
    tokens = jnp.asarray(np.random.default_rng(4).integers(0, 512, (2, 8)), jnp.int32)
    valid = jnp.ones((2, 8), bool)

    @jax.jit
    def forward(m):
        hidden, _ = m(m.embed(tokens), positions_from_valid(valid), valid)
        return hidden, m.logits(hidden)

    hidden, logits = forward(model)
    assert hidden.dtype == jnp.bfloat16
    assert logits.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(logits), np.asarray(forward(ref)[1]), atol=5e-3)


def _unrolled(model):
    """The same parameters run layer by layer in Python (``scan_layers=False``)."""
    graphdef, state = nnx.split(model)
    other = nnx.merge(graphdef, state)
    other.cfg = model.cfg.replace(scan_layers=False)
    return other


def test_scanned_stack_equals_the_unrolled_layers_in_loss_grads_and_cache():
    cfg = QwenConfig.preset("tiny", layers=3, vocab=64)
    tokens = jnp.asarray(np.random.default_rng(5).integers(0, 64, (2, 8)), jnp.int32)
    valid = jnp.asarray(np.arange(8)[None] < np.array([8, 5])[:, None])
    model = Qwen2(cfg, rngs=nnx.Rngs(0))
    assert model.layers.attn.q_proj.kernel[...].shape == (3, cfg.hidden, cfg.heads * cfg.head_dim)
    # the layers are initialised independently, not copies of one another
    kernels = np.asarray(model.layers.mlp.up_proj.kernel[...])
    assert not np.allclose(kernels[0], kernels[1]) and not np.allclose(kernels[1], kernels[2])

    def loss(m):
        hidden, _ = m(m.embed(tokens), positions_from_valid(valid), valid)
        return jnp.mean(jnp.where(valid[..., None], m.logits(hidden), 0.0) ** 2)

    value_and_grad = nnx.jit(nnx.value_and_grad(loss))
    base_loss, base_grads = value_and_grad(_unrolled(model))
    # remat in the scanned body (test_remat_keeps_loss_and_grads covers each policy against none)
    for remat in ("dots",):
        scanned = _unrolled(model)
        scanned.cfg = cfg.replace(remat=remat)
        got_loss, got_grads = value_and_grad(scanned)
        np.testing.assert_allclose(float(got_loss), float(base_loss), rtol=1e-6)
        for a, b in zip(jax.tree.leaves(nnx.state(got_grads)), jax.tree.leaves(nnx.state(base_grads)), strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-7, rtol=1e-5)

    @nnx.jit
    def cached(m):
        """Prefill 5 slots, then 3 more in one call: the stacked [layers, ...] cache carries across calls."""
        cache = m.init_cache(2, 8)
        emb = m.embed(tokens)
        positions = positions_from_valid(valid)
        first, cache = m(emb[:, :5], positions[:, :5], valid[:, :5], cache=cache)
        second, cache = m(emb[:, 5:], positions[:, 5:], valid[:, 5:], cache=cache)
        return jnp.concatenate([first, second], axis=1), cache

    hidden_scan, cache_scan = cached(model)
    hidden_loop, cache_loop = cached(_unrolled(model))
    full, _ = nnx.jit(lambda m: m(m.embed(tokens), positions_from_valid(valid), valid))(model)
    assert cache_scan.keys.shape == (3, 2, 8, cfg.kv_heads, cfg.head_dim) and int(cache_scan.index) == 8
    np.testing.assert_allclose(np.asarray(hidden_scan), np.asarray(hidden_loop), atol=1e-6)
    np.testing.assert_allclose(np.asarray(cache_scan.keys), np.asarray(cache_loop.keys), atol=1e-6)
    np.testing.assert_allclose(np.asarray(hidden_scan)[np.asarray(valid)], np.asarray(full)[np.asarray(valid)],
                               atol=1e-5)
    with pytest.raises(ValueError, match="KV cache has 2 layers, the model 3"):
        model(model.embed(tokens), positions_from_valid(valid), valid,
              cache=Qwen2(cfg.replace(layers=2), rngs=nnx.Rngs(0)).init_cache(2, 8))


def test_trace_of_the_scanned_stack_does_not_grow_with_depth():
    tokens = jnp.zeros((1, 4), jnp.int32)
    valid = jnp.ones((1, 4), bool)

    def trace_size(layers, scan):
        cfg = QwenConfig.preset("tiny", layers=layers, vocab=64, scan_layers=scan, remat="dots")
        graphdef, state = nnx.split(nnx.eval_shape(lambda: Qwen2(cfg, rngs=nnx.Rngs(0))))

        def loss(state):
            m = nnx.merge(graphdef, state)
            hidden, _ = m(m.embed(tokens), positions_from_valid(valid), valid)
            return jnp.sum(hidden)

        return len(str(jax.make_jaxpr(jax.value_and_grad(loss))(state)))

    assert trace_size(2, True) == trace_size(6, True)  # one traced body whatever the depth
    assert trace_size(6, False) > 1.5 * trace_size(2, False)  # the unrolled baseline grows with it


def test_linear_kernel_gradient_as_plain_gemm_equals_autodiff_of_a_dot():
    from motionvla_jax.models.layers import linear_apply

    x = jax.random.normal(jax.random.key(0), (2, 5, 16))
    w = jax.random.normal(jax.random.key(1), (16, 8))
    plain = jax.jit(jax.value_and_grad(lambda x, w: jnp.sum(jnp.sin(jnp.dot(x, w))), argnums=(0, 1)))(x, w)
    def f(x, w):
        return jnp.sum(jnp.sin(linear_apply(x, w)))

    for loss in (f, jax.checkpoint(f, policy=jax.checkpoint_policies.dots_with_no_batch_dims_saveable)):
        ours = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))(x, w)
        for a, b in zip(jax.tree.leaves(plain), jax.tree.leaves(ours), strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-6)
