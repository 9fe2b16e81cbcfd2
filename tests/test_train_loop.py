"""Training end to end on fixture datasets in their real RLDS schema: the tiny preset learns, a stopped run resumes
to the same curve and the same batches (also after SIGTERM), stage 2 starts from stage 1's params, a damaged latest
checkpoint falls back to the one before, and the curves plot.

The runs use the 8 host CPU devices of the test session (FSDP over 8); a persistent compilation cache makes the
repeated compiles of the same step cheap.
"""

import collections
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from motionvla_jax.data import fixtures
from motionvla_jax.train import presets
from motionvla_jax.train.checkpoint import load_inference
from motionvla_jax.train.loop import train
from motionvla_jax.train.metrics import latest_rows, read_metrics

STEPS = 6


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("rlds")
    fixtures.write_fixture("libero_spatial_no_noops", root, num_episodes=4, seed=0, num_steps=(10, 14))
    fixtures.write_fixture("jaco_play", root, num_episodes=3, seed=1)
    return str(root)


def config(data_dir, name="tiny-finetune-libero_spatial", **changes):
    base = presets.get(name)
    data = dataclasses.replace(base.data, data_dir=data_dir, **changes.pop("data", {}))
    fields = {"steps": STEPS, "checkpoint": dataclasses.replace(base.checkpoint, every=3, async_save=True),
              "log": dataclasses.replace(base.log, progress=False, tensorboard=True)}
    return base.replace(data=data, **{**fields, **changes})


def losses(workdir):
    return [row["loss"] for row in latest_rows(read_metrics(workdir))]


LOOKUPS = collections.Counter()  # what full_run's train() looked up, per dataset (spec, source, statistics)


def _count_lookups(mp: pytest.MonkeyPatch) -> None:
    from motionvla_jax.data import registry, sources, stats

    get, init, statistics = registry.get, sources.StandardSource.__init__, stats.dataset_statistics

    def counting_get(name, data_dir=None):
        LOOKUPS["spec", name] += 1
        return get(name, data_dir)

    def counting_init(self, dataset, data_dir, split="train", **kwargs):
        init(self, dataset, data_dir, split, **kwargs)
        LOOKUPS["source", self.spec.name, split] += 1

    def counting_statistics(dataset, data_dir, **kwargs):
        LOOKUPS["statistics", getattr(dataset, "name", dataset)] += 1
        return statistics(dataset, data_dir, **kwargs)

    mp.setattr(registry, "get", counting_get)
    mp.setattr(sources.StandardSource, "__init__", counting_init)
    mp.setattr(stats, "dataset_statistics", counting_statistics)


@pytest.fixture(scope="module")
def full_run(data_dir, compile_cache, tmp_path_factory):
    workdir = tmp_path_factory.mktemp("full")
    with pytest.MonkeyPatch.context() as mp:
        _count_lookups(mp)
        result = train(config(data_dir), str(workdir))
    return workdir, result


def test_train_resolves_each_dataset_spec_source_and_statistics_once(full_run):
    """Followed through train(config) to its last checkpoint: the registry is asked once per dataset, its training
    split opened once and its statistics computed once (they read the "all" split, opened once by them); the
    pipeline's ResolvedDataset is handed down to everything else."""
    names = presets.get("tiny-finetune-libero_spatial").data.datasets
    assert LOOKUPS == collections.Counter({key: 1 for name in names for key in (
        ("spec", name), ("source", name, "train"), ("source", name, "all"), ("statistics", name))}), dict(LOOKUPS)


def test_tiny_preset_learns_and_logs_every_metric(full_run):
    workdir, result = full_run
    assert result.step == STEPS and not result.preempted
    rows = latest_rows(read_metrics(workdir))
    assert [r["step"] for r in rows] == list(range(1, STEPS + 1))
    for key in ("loss", "motion_accuracy", "action_accuracy", "action_l1", "lr", "grad_norm", "tokens_per_s",
                "step_time_s", "data_wait_share", "mfu", "skips"):
        assert all(np.isfinite(r[key]) for r in rows), key
    loss = [r["loss"] for r in rows]
    assert loss[-1] < loss[0] - 1.0, loss  # clearly falls within a few steps
    assert rows[-1]["lr"] == pytest.approx(1e-2)
    assert any(p.name.startswith("events.out.tfevents") for p in (workdir / "tensorboard").iterdir())
    saved = json.loads((workdir / "config.json").read_text())
    assert saved["name"] == "tiny-finetune-libero_spatial" and saved["steps"] == STEPS
    assert sorted(int(p.name) for p in (workdir / "checkpoints").iterdir() if p.name.isdigit()) == [3, 6]


def test_stopped_run_resumes_to_the_same_curve_and_batches(full_run, data_dir, tmp_path):
    workdir, _ = full_run
    half = train(config(data_dir, steps=STEPS // 2), str(tmp_path))
    assert half.step == STEPS // 2
    resumed = train(config(data_dir), str(tmp_path))  # same command, larger --steps
    assert resumed.step == STEPS
    assert losses(tmp_path) == losses(workdir)  # bitwise on CPU
    # The data iterators stand at the same position: the same batches were read.
    state = f"checkpoints/{STEPS}/data/process_0-of-1.json"
    assert json.loads((tmp_path / state).read_text()) == json.loads((workdir / state).read_text())


def test_sigterm_saves_and_the_same_command_resumes(full_run, data_dir, compile_cache, tmp_path):
    workdir, _ = full_run
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(compile_cache),
           "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0"}
    command = [sys.executable, "-m", "motionvla_jax.cli", "train", "tiny-finetune-libero_spatial", "--workdir",
               str(tmp_path), "--data-dir", data_dir, "--steps", str(STEPS), "--checkpoint.every", "3",
               "--log.no-progress"]
    proc = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    metrics = tmp_path / "metrics.jsonl"
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and proc.poll() is None:
        if metrics.exists() and len(metrics.read_text().splitlines()) >= 2:
            break
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    output, _ = proc.communicate(timeout=240)
    assert proc.returncode == 0, output[-3000:]
    stopped = sorted(int(p.name) for p in (tmp_path / "checkpoints").iterdir() if p.name.isdigit())
    assert stopped and stopped[-1] < STEPS, (stopped, output[-2000:])
    assert "SIGTERM" in output and "Traceback" not in output
    train(config(data_dir), str(tmp_path))
    assert losses(tmp_path) == losses(workdir)


def test_stage_two_starts_from_stage_one_params(data_dir, compile_cache, tmp_path):
    from flax import nnx

    from motionvla_jax.train import state as st
    from motionvla_jax.train.loop import Trainer, build_mesh, init_params

    stage1 = config(data_dir, name="tiny-pretrain-oxe7", steps=2, data={"datasets": ("jaco_play",)})
    train(stage1, str(tmp_path / "stage1"))
    loaded = load_inference(tmp_path / "stage1")
    assert loaded.step == 2 and loaded.config == stage1 and set(loaded.statistics) == {"jaco_play"}
    stage2 = config(data_dir).replace(init=dataclasses.replace(config(data_dir).init, kind="checkpoint",
                                                               checkpoint=str(tmp_path / "stage1")))
    trainer = Trainer(stage2, build_mesh(stage2), num_datasets=1)
    trainable, rest = init_params(stage2, trainer.parts, trainer.shardings)
    want = nnx.to_pure_dict(nnx.state(loaded.model))
    got = trainer.parts.merge(trainable, rest)
    for (path, a), (_, b) in zip(jax.tree_util.tree_leaves_with_path(nnx.to_pure_dict(nnx.state(got))),
                                 jax.tree_util.tree_leaves_with_path(want)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=str(path))
    fresh = init_params(config(data_dir), trainer.parts, trainer.shardings)[0]
    assert st.count(fresh) == st.count(trainable)
    assert not np.array_equal(np.asarray(jax.tree.leaves(fresh)[0]), np.asarray(jax.tree.leaves(trainable)[0]))


def test_damaged_latest_checkpoint_falls_back_to_the_one_before(full_run, tmp_path, caplog):
    import shutil

    workdir, _ = full_run
    copy = tmp_path / "run"
    shutil.copytree(workdir, copy)
    blobs = [p for p in (copy / "checkpoints" / str(STEPS) / "params" / "d").rglob("*") if p.is_file()]
    assert blobs
    for blob in blobs:  # the array data of the newest step
        blob.write_bytes(b"\0" * 16)
    loaded = load_inference(copy)
    assert loaded.step == 3
    assert any(f"checkpoints/{STEPS}: checkpoint cannot be restored" in r.getMessage() for r in caplog.records)


def test_plot_metrics_writes_a_png(full_run, tmp_path, capsys):
    from motionvla_jax import cli

    workdir, _ = full_run
    assert cli.main(["plot", "metrics", str(workdir), "--out", str(tmp_path / "curves.png")]) == 0
    png = tmp_path / "curves.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    assert cli.main(["plot", "metrics", str(tmp_path / "nothing"), "--out", str(png)]) == 2
    assert "no metrics" in capsys.readouterr().err


def test_hf_init_through_train_starts_from_the_imported_llm(data_dir, compile_cache, tmp_path):
    """``init.kind="hf"`` (what every real run needs) through ``train()``: a Qwen2 exported as a Hugging Face
    directory is the LLM the run starts from; its first step has the warmup's learning rate 0, so the step-1
    checkpoint holds exactly the imported weights (seed 7; a run that ignored them would hold the seed-0 init)."""
    from flax import nnx

    from motionvla_jax.convert.qwen2 import export_hf
    from motionvla_jax.models.qwen2 import Qwen2

    base = config(data_dir)
    assert base.optim.warmup_steps == 1  # step 0's learning rate is 0: nothing moves in the first update
    imported = Qwen2(base.model.llm, rngs=nnx.Rngs(7))
    export_hf(base.model.llm, nnx.state(imported, nnx.Param), tmp_path / "qwen")
    run = base.replace(steps=1, init=dataclasses.replace(base.init, kind="hf", llm_dir=str(tmp_path / "qwen")),
                       checkpoint=dataclasses.replace(base.checkpoint, every=1, async_save=False))
    train(run, str(tmp_path / "run"))
    loaded = load_inference(tmp_path / "run")
    assert loaded.step == 1 and loaded.config.init.kind == "hf"
    want = nnx.to_pure_dict(nnx.state(imported, nnx.Param))
    got = nnx.to_pure_dict(nnx.state(loaded.model.llm, nnx.Param))
    for (path, a), (_, b) in zip(jax.tree_util.tree_leaves_with_path(got), jax.tree_util.tree_leaves_with_path(want)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=str(path))
