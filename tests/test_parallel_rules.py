"""Mesh construction, logical-name resolution, and a sharded Qwen2 forward equal to the single-device one."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from jax.sharding import AxisType, PartitionSpec as P

from motionvla_jax.models.qwen2 import Qwen2, QwenConfig, positions_from_valid
from motionvla_jax.parallel.mesh import MeshConfigError, make_mesh
from motionvla_jax.parallel.rules import (
    DEFAULT_RULES,
    UnknownLogicalAxisError,
    constrain,
    extend_rules,
    logical_to_spec,
    shard_state,
    state_partition_specs,
)


def test_make_mesh_is_auto_and_fills_minus_one():
    mesh = make_mesh((2, -1), ("data", "model"))
    assert dict(zip(mesh.axis_names, mesh.axis_sizes)) == {"data": 2, "model": 4}
    assert mesh.axis_types == (AxisType.Auto, AxisType.Auto)


@pytest.mark.parametrize(
    "shape,names,msg",
    [((3, 4), ("data", "model"), "needs 12 devices"), ((2,), ("a", "b"), "differ in length"),
     ((-1, -1), ("a", "b"), "more than one -1"), ((2, 4), ("a", "a"), "repeat")],
)
def test_make_mesh_rejects_bad_shapes(shape, names, msg):
    with pytest.raises(MeshConfigError, match=msg):
        make_mesh(shape, names)


def test_logical_to_spec_literal_and_forgiving():
    assert logical_to_spec(("length", "embed", "mlp")) == P(None, "fsdp", "model")
    # batch already takes fsdp, so embed of the same activation is not sharded again
    assert logical_to_spec(("batch", "length", "embed")) == P(("data", "fsdp"))
    sizes = {"data": 2, "model": 4}
    # fsdp is absent from this mesh, so embed is replicated and batch uses data only
    assert logical_to_spec(("batch", "length", "embed"), mesh_axis_sizes=sizes) == P("data")
    # 2 kv heads cannot be split 4 ways; 8 can
    assert logical_to_spec(("batch", "kv_heads"), mesh_axis_sizes=sizes, shape=(4, 2)) == P("data")
    assert logical_to_spec(("batch", "kv_heads"), mesh_axis_sizes=sizes, shape=(4, 8)) == P("data", "model")
    # a mesh axis is used once per array: the second name that wants it stays replicated
    sizes3 = {"data": 2, "fsdp": 2, "model": 2}
    assert logical_to_spec(("batch", "embed"), mesh_axis_sizes=sizes3, shape=(4, 4)) == P(("data", "fsdp"))
    with pytest.raises(UnknownLogicalAxisError, match="'pixels'"):
        logical_to_spec(("pixels",))
    rules = extend_rules(DEFAULT_RULES, [("pixels", "data"), ("embed", None)])
    assert logical_to_spec(("pixels", "embed"), rules) == P("data")


def test_constrain_is_a_noop_without_mesh():
    x = jnp.ones((4, 8))
    assert constrain(x, ("batch", "embed")) is x


def _forward(m, tokens, valid):
    hidden, _ = m(m.embed(tokens), positions_from_valid(valid), valid)
    return m.logits(hidden)


@pytest.fixture(scope="module")
def tiny_case():
    """A tiny model with non-trivial weights, a right-padded batch, and its single-device logits."""
    cfg = QwenConfig.preset("tiny", vocab=256)
    graphdef, state = nnx.split(Qwen2(cfg, rngs=nnx.Rngs(0)))
    state = jax.tree.map(lambda x: x + 0.05 * jax.random.normal(jax.random.key(1), x.shape), state)
    model = nnx.merge(graphdef, state)
    tokens = jnp.asarray(np.random.default_rng(0).integers(0, 256, (4, 12)), jnp.int32)
    valid = jnp.asarray(np.arange(12)[None] < np.array([12, 9, 5, 1])[:, None])
    return model, tokens, valid, jax.jit(_forward)(model, tokens, valid)


@pytest.mark.parametrize(
    "shape,names,expected",
    [
        ((2, 4), ("data", "model"), {
            "embed_tokens.embedding": P("model"), "layers.attn.q_proj.kernel": P(None, None, "model"),
            "layers.attn.q_proj.bias": P(None, "model"), "layers.attn.o_proj.kernel": P(None, "model"),
            "layers.mlp.down_proj.kernel": P(None, "model"), "final_norm.scale": P(),
        }),
        ((2, 2, 2), ("data", "fsdp", "model"), {
            "embed_tokens.embedding": P("model", "fsdp"), "layers.attn.k_proj.kernel": P(None, "fsdp", "model"),
            "layers.mlp.gate_proj.kernel": P(None, "fsdp", "model"), "layers.attn_norm.scale": P(),
        }),
    ],
)
def test_sharded_forward_equals_single_device(tiny_case, shape, names, expected):
    from motionvla_jax.convert.mapping import flat_params

    model, tokens, valid, reference = tiny_case
    mesh = make_mesh(shape, names)
    graphdef, state = nnx.split(model)
    specs = {k: v for k, v in flat_params(state_partition_specs(state, mesh)).items()}
    for name, spec in expected.items():
        assert specs[name] == spec, name
    with jax.set_mesh(mesh):
        sharded_state = shard_state(state, mesh)
        placed = flat_params(sharded_state)
        assert placed["embed_tokens.embedding"].sharding.spec == expected["embed_tokens.embedding"]
        sharded = nnx.merge(graphdef, sharded_state)
        out = jax.jit(_forward)(sharded, tokens, valid)
    assert len(out.sharding.device_set) == 8
    np.testing.assert_allclose(np.asarray(out), np.asarray(reference), atol=2e-5, rtol=1e-5)
