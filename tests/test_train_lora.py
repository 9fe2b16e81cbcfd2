"""LoRA finetuning on the tiny preset: adapters change nothing at init, a step moves only adapters, the merged model
equals base + adapters, a LoRA checkpoint loads and serves like any other, resumes, and bad configs are one line.

One real 3-step run (fixture data in LIBERO's schema, checkpoints at steps 2 and 3) is shared by the tests; a
persistent compilation cache makes the later runs' compiles cheap.
"""

import dataclasses
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from motionvla_jax.data import fixtures
from motionvla_jax.models import lora
from motionvla_jax.models.layers import Linear
from motionvla_jax.models.stack import run_stack, stacked
from motionvla_jax.train import presets
from motionvla_jax.train import state as st
from motionvla_jax.train.checkpoint import load_inference
from motionvla_jax.train.config import LoraConfig, TrainConfigError
from motionvla_jax.train.loop import Trainer, build_mesh, init_params, train
from motionvla_jax.train.metrics import latest_rows, read_metrics

NAME = "tiny-finetune-libero_spatial-lora"
DATASET = "libero_spatial_no_noops"


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("rlds")
    fixtures.write_fixture(DATASET, root, num_episodes=2, seed=0, num_steps=(8, 10))
    return str(root)


def config(data_dir, steps=3, **changes):
    base = presets.get(NAME)
    return base.replace(data=dataclasses.replace(base.data, data_dir=data_dir), steps=steps,
                        checkpoint=dataclasses.replace(base.checkpoint, every=2, async_save=False),
                        log=dataclasses.replace(base.log, progress=False, tensorboard=False), **changes)


@pytest.fixture(scope="module")
def run(data_dir, compile_cache, tmp_path_factory):
    workdir = tmp_path_factory.mktemp("lora_run")
    train(config(data_dir), str(workdir))
    return workdir


def inputs(seed=0, batch=2, length=12):
    rng = np.random.default_rng(seed)
    return (rng.integers(0, 256, (batch, 28, 28, 3), dtype=np.uint8),
            rng.integers(0, 151_000, (batch, length)).astype(np.int32), np.array([length, 7][:batch], np.int32))


class _Block(nnx.Module):
    def __init__(self, rngs):
        self.down_proj = Linear(8, 6, axes=("mlp", "embed"), use_bias=False, rngs=rngs)


class _LLM(nnx.Module):
    def __init__(self, rngs):
        self.q_proj = Linear(6, 8, axes=("embed", "heads"), rngs=rngs)
        self.v_proj = Linear(6, 8, axes=("embed", "kv_heads"), rngs=rngs)  # not chosen below
        self.layers = stacked(_Block, 3, rngs)  # [3, 8, 6] kernels, as the Qwen2 decoder layers

    def __call__(self, x):
        y = self.q_proj(x) + self.v_proj(x)
        carry, _ = run_stack(self.layers, lambda layer, h, _: (h + layer.down_proj(y), None), x)
        return carry


class _Model(nnx.Module):
    def __init__(self, rngs):
        self.projector = _Block(rngs)  # every projector Linear is adapted with "projector"
        self.llm = _LLM(rngs)

    def __call__(self, x):
        return self.llm(self.projector.down_proj(jnp.tile(x, (1, 1, 4))[..., :8]))


def test_adapters_are_no_ops_at_init_stack_under_the_scan_drop_out_and_merge_into_the_kernels():
    model = _Model(nnx.Rngs(0))
    x = jax.random.normal(jax.random.key(1), (2, 5, 6))
    run = nnx.jit(lambda m, x: m(x))
    want = np.asarray(run(model, x))
    lora.attach(model, rank=2, alpha=4.0, dropout=0.5, modules=("q_proj", "down_proj", "projector"),
                rngs=nnx.Rngs(1))
    assert model.llm.v_proj.lora is None and len(list(lora.adapters(model))) == 3
    np.testing.assert_array_equal(np.asarray(run(model, x)), want)  # lora_b = 0: exactly the base
    stack = model.llm.layers.down_proj.lora
    assert stack.lora_a.shape == (3, 8, 2) and stack.lora_b.shape == (3, 2, 6) and stack.scale == 2.0
    assert stack.lora_a.get_metadata()["out_sharding"] == ("layers", "mlp", "lora_rank")
    assert stack.lora_b.get_metadata()["out_sharding"] == ("layers", "lora_rank", "embed")
    mesh = jax.make_mesh((1, 2, 1), ("data", "fsdp", "model"), devices=jax.devices()[:2])
    specs = st.pure_shardings(nnx.state(model, lora.is_adapter), mesh)
    assert specs["llm"]["layers"]["down_proj"]["lora"]["lora_b"].spec == jax.sharding.PartitionSpec(None, None, "fsdp")
    assert not np.array_equal(*np.asarray(stack.lora_a[...])[:2])  # each layer its own A

    for index, (_, linear) in enumerate(lora.adapters(model)):
        b = linear.lora.lora_b
        b[...] = 0.1 * jax.random.normal(jax.random.fold_in(jax.random.key(2), index), b.shape)
    adapted = np.asarray(run(model, x))
    # Base + adapters by hand for the stacked layer: kernel_i + scale * A_i @ B_i, layer by layer.
    merged = lora.merge_into(_copy(model))
    assert all(linear.lora is None for _, linear in nnx.iter_modules(merged) if isinstance(linear, Linear))
    kernel = np.asarray(model.llm.layers.down_proj.kernel[...])
    a, b = np.asarray(stack.lora_a[...]), np.asarray(stack.lora_b[...])
    np.testing.assert_allclose(np.asarray(merged.llm.layers.down_proj.kernel[...]), kernel + 2.0 * a @ b, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(run(merged, x)), adapted, rtol=1e-4, atol=1e-4)

    # Dropout only with a step's keys: the same keys draw the same masks, and each stacked layer its own key.
    lora.enable_dropout(model, jax.random.key(0))
    assert stack.dropout_key.shape == (3, 2)
    dropped = np.asarray(run(model, x))
    assert np.max(np.abs(dropped - adapted)) > 1e-3
    lora.enable_dropout(model, jax.random.key(0))
    np.testing.assert_array_equal(np.asarray(run(model, x)), dropped)


def _with_params(model, params):
    graphdef, state = nnx.split(model)
    nnx.replace_by_pure_dict(state, params)
    return nnx.merge(graphdef, state)


def _copy(model):
    graphdef, state = nnx.split(model)
    return nnx.merge(graphdef, jax.tree.map(jnp.copy, state))


def test_a_step_trains_only_the_adapters_and_saves_the_merged_model(run, data_dir):
    cfg = config(data_dir)
    trainer = Trainer(cfg, build_mesh(cfg), num_datasets=1)
    fresh, base = init_params(cfg, trainer.parts, trainer.shardings)
    from motionvla_jax.train import checkpoint as ckpt

    with ckpt.manager(run, read_only=True) as mgr:
        two, three = (ckpt.restore(mgr, params_target=None, state_target=trainer.state_target(), step=step)[1][
            ckpt.STATE] for step in (2, 3))
    adapters = three["adapters"]
    # The train state holds the adapters and their AdamW moments only.
    paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_leaves_with_path(adapters)]
    assert paths and all("'lora'" in p for p in paths)
    assert 2 * st.count(adapters) <= st.count(three["opt_state"]) <= 2 * st.count(adapters) + 4
    # Step 1 runs at lr 0 (warmup); step 2 moves every lora_b. lora_a has no gradient while lora_b = 0, so it only
    # moves at step 3.
    moved = [not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(two["adapters"]), jax.tree.leaves(fresh))]
    assert moved == [False, True] * 7
    assert all(not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(adapters), jax.tree.leaves(two["adapters"])))

    # The params item: the frozen base bitwise where no adapter sits, base + scale * A @ B where one does.
    loaded = load_inference(run).model
    merged = nnx.to_pure_dict(nnx.state(loaded))
    model = trainer.parts.merge(adapters, base)
    # Logits: at init (lora_b = 0) the LoRA model is its base bitwise; trained, the merged model is base + adapters.
    forward, args = nnx.jit(lambda m, *a: m(*a)), inputs()
    base_logits = np.asarray(forward(_with_params(loaded, base), *args))
    np.testing.assert_array_equal(np.asarray(forward(trainer.parts.merge(fresh, base), *args)), base_logits)
    adapted = np.asarray(forward(model, *args))
    assert np.max(np.abs(adapted - base_logits)) > 1e-3
    np.testing.assert_allclose(np.asarray(forward(loaded, *args)), adapted, rtol=1e-5, atol=1e-5)
    with_adapter = {tuple(str(k) for k in path) for path, _ in lora.adapters(model)}
    assert jax.tree.structure(merged) == jax.tree.structure(base)
    flat_merged = dict(jax.tree_util.tree_flatten_with_path(merged)[0])
    checked = 0
    for path, value in jax.tree_util.tree_flatten_with_path(base)[0]:
        keys = tuple(k.key for k in path)
        got = np.asarray(flat_merged[path])
        if keys[-1] == "kernel" and keys[:-1] in with_adapter:
            linear = model
            for key in keys[:-1]:
                linear = getattr(linear, key)
            want = np.asarray(value, np.float32) + np.asarray(linear.lora.delta())
            assert not np.array_equal(got, np.asarray(value))
            np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)
            checked += 1
        else:
            np.testing.assert_array_equal(got, np.asarray(value), err_msg=str(keys))
    assert checked == 7


def test_lora_checkpoint_serves_through_the_policy_and_starts_a_next_stage(run, data_dir):
    from motionvla_jax.policy import Policy

    policy = Policy.from_checkpoint(str(run))
    assert policy.step == 3 and policy.metadata["config_name"] == NAME and policy.unnorm_key == DATASET
    image = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    result = policy.infer(image, "put the bowl on the plate")
    assert result.action.shape == (7,) and np.all(np.isfinite(result.action))
    # A LoRA stage 2 from this checkpoint: its base is the merged model, its adapters start fresh (B = 0).
    cfg = config(data_dir).replace(init=dataclasses.replace(presets.get(NAME).init, kind="checkpoint",
                                                            checkpoint=str(run)))
    trainer = Trainer(cfg, build_mesh(cfg), num_datasets=1)
    adapters, base = init_params(cfg, trainer.parts, trainer.shardings)
    want = nnx.to_pure_dict(nnx.state(policy.model))
    for a, b in zip(jax.tree.leaves(base), jax.tree.leaves(want), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert all(not np.any(np.asarray(b)) for b in jax.tree.leaves(adapters)[1::2])  # lora_b leaves are zero


def test_lora_run_resumes_to_the_same_curve(run, data_dir, tmp_path):
    from motionvla_jax.train import checkpoint as ckpt

    resumed = tmp_path / "resumed"  # the run as if stopped after its step-2 save
    shutil.copytree(run, resumed)
    shutil.rmtree(resumed / "checkpoints" / "3")
    assert train(config(data_dir), str(resumed)).step == 3  # adapters + AdamW from state, the base from init
    rows = latest_rows(read_metrics(resumed))
    assert [r["step"] for r in rows] == [1, 2, 3]
    assert [r["loss"] for r in rows] == [r["loss"] for r in latest_rows(read_metrics(run))]  # bitwise on CPU
    target = Trainer(config(data_dir), build_mesh(config(data_dir)), num_datasets=1).state_target()
    states = []
    for workdir in (run, resumed):
        with ckpt.manager(workdir, read_only=True) as mgr:
            states.append(ckpt.restore(mgr, params_target=None, state_target=target, step=3)[1][ckpt.STATE])
    for a, b in zip(jax.tree.leaves(states[0]), jax.tree.leaves(states[1]), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize("field, value, message", [
    ("rank", 0, "lora.rank: must be an integer >= 1"),
    ("alpha", 0.0, "lora.alpha: must be > 0"),
    ("dropout", 1.0, "lora.dropout: must be in [0, 1)"),
    ("modules", ("q_proj", "qkv"), "lora.modules: ['qkv'] are not among"),
    ("param_dtype", "float8", "lora.param_dtype: must be one of"),
])
def test_bad_lora_configs_are_one_line_naming_the_field(field, value, message):
    with pytest.raises(TrainConfigError) as err:
        LoraConfig(**{field: value})
    assert str(err.value).startswith(message) and "\n" not in str(err.value)


def test_lora_configs_that_do_not_fit_the_model_or_the_command_line():
    base = presets.get(NAME)
    with pytest.raises(TrainConfigError, match=r"^lora\.rank: 64 exceeds the 64 x 32 k_proj layer"):
        base.replace(lora=dataclasses.replace(base.lora, rank=64))
    with pytest.raises(TrainConfigError, match=r"^optim\.freeze: with lora\.enabled only the adapters train"):
        base.replace(optim=dataclasses.replace(base.optim, freeze=("vision",)))
    from motionvla_jax.train.cli import resolve

    with pytest.raises(ValueError, match="lora.dropout: must be in"):
        resolve(NAME, ["--lora.dropout", "2"])
    assert resolve(NAME, ["--lora.rank", "8"]).lora.rank == 8


def test_finetuning_from_a_base_checkpoint_reuses_its_statistics(run, tmp_path):
    from motionvla_jax.data import stats
    from motionvla_jax.policy import Policy
    from motionvla_jax.train.checkpoint import CheckpointError

    other = tmp_path / "rlds"  # the same robot's data, recorded again: its own statistics differ
    fixtures.write_fixture(DATASET, other, num_episodes=2, seed=5, num_steps=(8, 10))
    base = load_inference(run).statistics[DATASET]
    own = stats.dataset_statistics(DATASET, other)
    assert own["action"]["q99"] != base["action"]["q99"]
    init = dataclasses.replace(presets.get(NAME).init, kind="checkpoint", checkpoint=str(run),
                               reuse_statistics=(DATASET,))
    assert train(config(str(other), steps=1, init=init), str(tmp_path / "stage2")).step == 1
    policy = Policy.from_checkpoint(str(tmp_path / "stage2"))
    assert policy.statistics[DATASET] == base  # stored in the new checkpoint and used to de-normalize
    assert policy.action_statistics["q99"] == base["action"]["q99"]

    missing = dataclasses.replace(init, reuse_statistics=(f"{DATASET}=bridge_orig",))
    with pytest.raises(CheckpointError, match=r"^init\.reuse_statistics: .*/checkpoints/3/assets has no statistics "
                                              r"for dataset 'bridge_orig' \(wanted for 'libero_spatial_no_noops'"):
        train(config(str(other), steps=1, init=missing), str(tmp_path / "missing"))
