"""The plan on paper (train.roofline), sharding fallbacks made visible (parallel.rules), max_targets refused early."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.sharding import NamedSharding, PartitionSpec as P

from motionvla_jax.parallel import rules
from motionvla_jax.train import roofline as R


def test_hardware_names_and_the_published_peaks():
    chip, count = R.parse_hardware("h100x8")
    assert (chip.bf16_flops, chip.hbm_bytes_per_s, chip.link_bytes_per_s, count) == (989e12, 3.35e12, 900e9, 8)
    chip, count = R.parse_hardware("A100x16")
    assert (chip.bf16_flops, chip.hbm_bytes_per_s, chip.link_bytes_per_s, count) == (312e12, 2.039e12, 600e9, 16)
    chip, count = R.parse_hardware("v5p-64")  # TensorCores: 2 per chip
    assert (chip.bf16_flops, chip.hbm_bytes_per_s, chip.link_bytes_per_s, count) == (459e12, 2.765e12, 600e9, 32)
    for bad in ("h100", "v5p-7", "tpu8", "h100x0"):
        with pytest.raises(R.HardwareError, match="--hardware"):
            R.parse_hardware(bad)


def test_collectives_of_a_compiled_program_count_loop_trips_and_ring_factors():
    """A psum of a 4 KiB shard inside a 3-step scan on 8 devices: each device sends 3 x 2 x 7/8 x 4096 bytes."""
    mesh = jax.make_mesh((8,), ("x",))

    def f(x, y):
        def body(c, _):
            reduce = jax.shard_map(lambda a: jax.lax.psum(a, "x"), mesh=mesh, in_specs=P("x"), out_specs=P("x"))
            return reduce(c * 1.5), None
        gathered = jax.lax.with_sharding_constraint(y * 2.0, NamedSharding(mesh, P()))
        return jax.lax.scan(body, x, None, length=3)[0], gathered

    x = jax.ShapeDtypeStruct((8 * 1024,), jnp.float32, sharding=NamedSharding(mesh, P("x")))
    y = jax.ShapeDtypeStruct((8 * 256,), jnp.float32, sharding=NamedSharding(mesh, P("x")))
    out = (NamedSharding(mesh, P("x")), NamedSharding(mesh, P()))
    sent = R.collective_bytes(jax.jit(f, out_shardings=out).lower(x, y).compile().as_text(), 8)
    assert sent["all-reduce"] == 3 * 2 * 7 / 8 * 4096
    assert sent["all-gather"] == 7 / 8 * 8 * 256 * 4  # the gathered result, (n-1)/n of it from the others


def test_roofline_times_mfu_and_hours():
    chip, count = R.parse_hardware("h100x8")
    roof = R.roofline(chip, count, model_flops=8 * 989e12 * 0.5, bytes_per_device=3.35e12 * 0.1,
                      collectives={"all-gather": 450e9 * 0.2, "all-reduce": 0.0})
    assert roof.compute_s == pytest.approx(0.5) and roof.memory_s == pytest.approx(0.1)
    assert roof.network_s == pytest.approx(0.2)  # per direction: half of NVLink's 900 GB/s
    assert roof.step_s == pytest.approx(0.7) and roof.mfu == pytest.approx(0.5 / 0.7) and roof.bound == "compute"
    assert R.run_hours(989e12 * 8 * 3600, 10, chip, 8, 0.5) == pytest.approx(20.0)
    # Beyond one 8-GPU node the collectives run at the scale-out network's speed.
    assert R.roofline(chip, 16, model_flops=1.0, bytes_per_device=0.0,
                      collectives={"all-gather": 50e9}).network_s == pytest.approx(1.0)  # 400 Gb/s


def test_fallbacks_name_the_axis_and_why():
    sizes = {"data": 1, "fsdp": 4, "model": 4}
    assert rules.fallbacks(("kv_heads", "head_dim"), mesh_axis_sizes=sizes, shape=(2, 64)) == [
        rules.Fallback(0, "kv_heads", "model", "2 is not divisible by 4 (model=4)")]
    assert rules.fallbacks(("embed", "mlp"), mesh_axis_sizes=sizes, shape=(8, 64)) == []
    assert rules.fallbacks(("batch", "embed"), mesh_axis_sizes={"data": 2, "fsdp": 4}, shape=(6, 64)) == [
        rules.Fallback(0, "batch", "fsdp", "6 is not divisible by 8 (data=2 x fsdp=4)")]
    taken = rules.extend_rules(rules.DEFAULT_RULES, [("mlp", "fsdp")])
    (fallback,) = rules.fallbacks(("embed", "mlp"), taken, mesh_axis_sizes=sizes, shape=(8, 64))
    assert (fallback.dim, fallback.axis) == (1, "fsdp") and "already shards" in fallback.why
    # A mesh without the axis, or with it at size 1, is no fallback.
    assert rules.fallbacks(("kv_heads",), mesh_axis_sizes={"fsdp": 8}, shape=(2,)) == []


def test_replication_report_lists_each_replicated_parameter_once():
    from flax import nnx

    class Tiny(nnx.Module):
        def __init__(self):
            init = nnx.initializers.zeros
            self.kv = nnx.Param(init(jax.random.key(0), (2, 16)), out_sharding=("kv_heads", "head_dim"),
                              eager_sharding=False)
            self.mlp = nnx.Param(init(jax.random.key(0), (16, 8)), out_sharding=("embed", "mlp"), eager_sharding=False)

    state = nnx.state(nnx.eval_shape(Tiny))
    mesh = jax.make_mesh((2, 4), ("fsdp", "model"))
    report = rules.replication_report(state, mesh)
    assert [(r.name, r.shape, r.axis) for r in report] == [("kv", (2, 16), "model")]
    assert report[0].line() == "kv [2, 16]: dim 0 (kv_heads) replicated instead of sharded on 'model': 2 is not " \
                               "divisible by 4 (model=4)"


def test_max_targets_overflow_is_refused_before_the_step():
    from motionvla_jax.train.loop import TargetsDroppedError, check_targets

    class Rows:
        loss_mask = np.zeros((2, 10), bool)
        lengths = np.array([10, 6])

    Rows.loss_mask[1, 1:9] = True  # 8 marked, but row 1 ends at 6: 5 targets count
    check_targets(Rows, 5, step=3, stage="finetune")
    check_targets(Rows, None, step=3, stage="finetune")
    with pytest.raises(TargetsDroppedError, match=r"batch of step 4 has a row \(#1 .*\) with 5 loss targets, more "
                                                  r"than max_targets=4"):
        check_targets(Rows, 4, step=3, stage="finetune")


def test_weight_traffic_counts_reads_per_micro_batch_and_the_sharded_update():
    assert R.weight_traffic(1000, 8, 4) == 4 * 3 * 1000 * 2 + 28 * 1000 / 8
