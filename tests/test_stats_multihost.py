"""`motionvla data stats` run by 1, 2 and 4 processes of one job (launch/local_multihost.sh): each reads its own
episodes and the merged q01/q99/min/max equal numpy's over the whole dataset exactly."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from motionvla_jax.data import fixtures, sources

ROOT = Path(__file__).resolve().parents[1]
NAME = "jaco_play"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    data_dir = tmp_path_factory.mktemp("rlds")
    fixtures.write_fixture(NAME, data_dir, num_episodes=7, seed=3)
    source = sources.open_dataset(NAME, data_dir, "all")
    episodes = [source[i] for i in range(len(source))]
    return data_dir, episodes


@pytest.mark.parametrize("processes", [1, 2, 4])
def test_sharded_statistics_equal_numpy_over_all_episodes(dataset, tmp_path, processes):
    data_dir, episodes = dataset
    out = tmp_path / "stats.json"
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    result = subprocess.run(
        ["bash", str(ROOT / "launch" / "local_multihost.sh"), str(processes), "--devices-per-process", "1", "--",
         sys.executable, "-m", "motionvla_jax.cli", "data", "stats", NAME, "--data-dir", str(data_dir),
         "--no-cache", "--out", str(out)], env=env, capture_output=True, timeout=300)
    stdout = result.stdout.decode()  # bytes: text mode would turn the bars' carriage returns into line ends
    assert result.returncode == 0, stdout[-3000:] + result.stderr.decode()[-3000:]
    # Each process read only its own episodes (its progress bar counts them) ...
    for i in range(processes):
        mine = len(range(i, len(episodes), processes))
        bars = [line for line in stdout.split("\n") if line.startswith(f"[{i}] ") and f"stats {NAME}" in line]
        assert bars and re.search(rf"100%.*\| {mine}/{mine} ", bars[-1].split("\r")[-1]), bars
    entry = json.loads(out.read_text())[NAME]
    actions = np.concatenate([e.actions for e in episodes]).astype(np.float32).astype(np.float64)
    states = np.concatenate([e.states for e in episodes]).astype(np.float32).astype(np.float64)
    # ... and the merge is exact where numpy's answer is one number of the data (or its interpolation).
    for key, expected in (("q01", np.quantile(actions, 0.01, axis=0)), ("q99", np.quantile(actions, 0.99, axis=0)),
                          ("min", actions.min(0)), ("max", actions.max(0))):
        assert entry["action"][key] == expected.tolist(), key
    assert entry["proprio"]["q01"] == np.quantile(states, 0.01, axis=0).tolist()
    assert entry["proprio"]["q99"] == np.quantile(states, 0.99, axis=0).tolist()
    np.testing.assert_allclose(entry["action"]["mean"], actions.mean(0), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(entry["action"]["std"], actions.std(0), rtol=1e-9, atol=1e-12)
    assert entry["num_trajectories"] == len(episodes) and entry["num_transitions"] == len(actions)
