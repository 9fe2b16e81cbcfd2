"""The sharded train step equals the single-device one: same loss, same gradients, on a (2, 2, 2) mesh of the 8 host
devices; gradient accumulation over micro-batches equals one big batch; the real 0.5B preset compiles AOT on an
abstract 8-device mesh without allocating the model."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from motionvla_jax.data import fixtures
from motionvla_jax.data.pipeline import build_pipeline
from motionvla_jax.data.sharding import to_global
from motionvla_jax.parallel.mesh import make_mesh
from motionvla_jax.train import presets
from motionvla_jax.train import state as st
from motionvla_jax.train.config import MESH_AXES, MeshConfig
from motionvla_jax.train.loop import Trainer, data_config, init_params
from motionvla_jax.train.step import make_train_step


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("rlds")
    fixtures.write_fixture("libero_spatial_no_noops", root, num_episodes=3, seed=2)
    base = presets.get("tiny-finetune-libero_spatial")
    config = base.replace(data=dataclasses.replace(base.data, data_dir=str(root)))
    pipeline = build_pipeline(data_config(config))
    batch = next(iter(pipeline))
    stats = [pipeline.statistics[n]["action"] for n in pipeline.datasets]
    return config, batch, stats


def _sgd_step(config, mesh, batch, stats, accum=1):
    """Loss and gradient (SGD with lr 1 makes the update minus the gradient) of one step on ``mesh``."""
    trainer = Trainer(config, mesh, num_datasets=len(stats))
    trainer.set_statistics(stats)
    tx = optax.sgd(1.0)
    step = make_train_step(trainer.parts, tx, accum=accum, max_targets=config.max_targets,
                           schedule=optax.constant_schedule(1.0))
    opt_shardings = st.opt_state_shardings(tx, trainer.abstract[0], trainer.shardings[0], mesh)
    trainable, rest = init_params(config, trainer.parts, trainer.shardings)
    opt_state = jax.jit(tx.init, out_shardings=opt_shardings)(trainable)
    with jax.set_mesh(mesh):
        fn = jax.jit(step, in_shardings=(trainer.shardings[0], trainer.shardings[1], opt_shardings,
                                         trainer.replicated, trainer.batch_sharding,
                                         jax.tree.map(lambda _: trainer.replicated, trainer.table)))
        new, _, metrics = fn(trainable, rest, opt_state, jnp.int32(0), to_global(batch, mesh), trainer.table)
    grads = jax.tree.map(lambda a, b: np.asarray(a, np.float64) - np.asarray(b, np.float64), trainable, new)
    return jax.device_get(metrics), grads, new


def test_sharded_step_equals_one_device(setup):
    config, batch, stats = setup
    one = make_mesh((1, 1, 1), MESH_AXES, jax.devices()[:1])
    cube = make_mesh((2, 2, 2), MESH_AXES)
    m1, g1, _ = _sgd_step(config.replace(mesh=MeshConfig(1, 1, 1)), one, batch, stats)
    m8, g8, new8 = _sgd_step(config.replace(mesh=MeshConfig(2, 2, 2)), cube, batch, stats)
    assert abs(float(m1["loss"]) - float(m8["loss"])) <= 1e-5
    for key in ("motion_accuracy", "action_accuracy", "num_targets"):
        assert float(m1[key]) == pytest.approx(float(m8[key]), abs=1e-6), key
    for (path, a), (_, b) in zip(jax.tree_util.tree_leaves_with_path(g1), jax.tree_util.tree_leaves_with_path(g8)):
        np.testing.assert_allclose(a, b, atol=1e-5, rtol=1e-4, err_msg=jax.tree_util.keystr(path))
    # The parameters really are split over the cube (not replicated everywhere).
    embed = new8["llm"]["embed_tokens"]["embedding"]
    assert embed.addressable_shards[0].data.shape[1] < embed.shape[1]


def test_gradient_accumulation_equals_one_big_batch(setup):
    config, batch, stats = setup
    one = config.replace(mesh=MeshConfig(1, 1, 1))
    mesh = make_mesh((1, 1, 1), MESH_AXES, jax.devices()[:1])
    m1, g1, _ = _sgd_step(one, mesh, batch, stats, accum=1)
    # Rows differ in their number of targets: the accumulated gradient must weight micro-batches by targets.
    per_row = (np.asarray(batch.loss_mask)[:, 1:] & (np.arange(1, batch.seq_len) < np.asarray(batch.lengths)[:, None]))
    assert len(set(per_row.sum(axis=1).tolist())) > 1, "the fixture rows should differ in their target counts"
    m2, g2, _ = _sgd_step(one, mesh, batch, stats, accum=2)
    assert float(m1["loss"]) == pytest.approx(float(m2["loss"]), abs=1e-5)
    for a, b in zip(jax.tree.leaves(g1), jax.tree.leaves(g2)):
        np.testing.assert_allclose(a, b, atol=1e-5, rtol=1e-4)


def test_aot_compiles_the_real_half_billion_preset_on_eight_abstract_devices():
    from motionvla_jax.train.aot import aot_check

    report = aot_check(presets.get("0.5b-finetune-libero_spatial"), 8)
    assert report.devices == 8 and report.mesh == {"data": 1, "fsdp": 8, "model": 1}
    assert report.grad_accum == 512 // (16 * 8)
    assert 1.1e9 < report.params < 1.3e9  # Qwen2.5-0.5B + SigLIP so400m + DINOv2-L
    assert 0 < report.argument_gib < 4 and report.flops_per_step > 1e14
    assert "per device: arguments" in "\n".join(report.lines())
