"""Two JAX processes (4 CPU devices each) started by ``launch/local_multihost.sh`` train one model together and match
a one-process run of the same global batch on 8 devices."""

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from motionvla_jax.data import fixtures
from motionvla_jax.train import presets
from motionvla_jax.train.loop import train
from motionvla_jax.train.metrics import latest_rows, read_metrics

ROOT = Path(__file__).resolve().parents[1]
STEPS = 3


def test_two_processes_train_together_like_one(tmp_path):
    data_dir = tmp_path / "rlds"
    fixtures.write_fixture("libero_spatial_no_noops", data_dir, num_episodes=4, seed=5)
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    command = ["bash", str(ROOT / "launch" / "local_multihost.sh"), "2", "--devices-per-process", "4", "--",
               sys.executable, "-m", "motionvla_jax.cli", "train", "tiny-finetune-libero_spatial", "--workdir",
               str(tmp_path / "two"), "--data-dir", str(data_dir), "--steps", str(STEPS), "--log.no-progress"]
    result = subprocess.run(command, env=env, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-4000:]
    two = latest_rows(read_metrics(tmp_path / "two"))
    # Both processes wrote their own data-iterator state into the shared checkpoint.
    data_item = tmp_path / "two" / "checkpoints" / str(STEPS) / "data"
    assert sorted(p.name for p in data_item.glob("process_*.json")) == ["process_0-of-2.json", "process_1-of-2.json"]

    base = presets.get("tiny-finetune-libero_spatial")
    one_config = base.replace(data=dataclasses.replace(base.data, data_dir=str(data_dir)), steps=STEPS,
                              log=dataclasses.replace(base.log, progress=False))
    train(one_config, str(tmp_path / "one"))
    one = latest_rows(read_metrics(tmp_path / "one"))
    assert [r["step"] for r in two] == [r["step"] for r in one] == list(range(1, STEPS + 1))
    for a, b in zip(one, two):
        assert a["loss"] == pytest.approx(b["loss"], abs=1e-5)
        assert a["num_targets"] == b["num_targets"]
    saved = json.loads((tmp_path / "two" / "config.json").read_text())
    assert saved["batch_size"] == 8
