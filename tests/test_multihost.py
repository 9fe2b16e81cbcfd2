"""Multi-host input for real: two JAX processes (4 CPU devices each) joined through jax.distributed.

Each reads its own shard of the same pipeline; the host-local batches become one global array on an 8-device mesh
and a jitted reduction runs across both processes.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from motionvla_jax.data import fixtures, pipeline
from motionvla_jax.parallel import distributed

ROOT = Path(__file__).resolve().parents[1]


def test_env_process_group_is_validated():
    assert distributed.process_group_from_env({}) is None
    env = {"MOTIONVLA_COORDINATOR": "127.0.0.1:1234", "MOTIONVLA_NUM_PROCESSES": "2", "MOTIONVLA_PROCESS_ID": "1"}
    assert distributed.process_group_from_env(env) == ("127.0.0.1:1234", 2, 1)
    with pytest.raises(distributed.DistributedConfigError, match="MOTIONVLA_PROCESS_ID missing"):
        distributed.process_group_from_env({k: v for k, v in env.items() if k != "MOTIONVLA_PROCESS_ID"})
    with pytest.raises(distributed.DistributedConfigError, match=r"must be in \[0"):
        distributed.process_group_from_env({**env, "MOTIONVLA_PROCESS_ID": "2"})
    with pytest.raises(distributed.DistributedConfigError, match="host:port"):
        distributed.process_group_from_env({**env, "MOTIONVLA_COORDINATOR": "localhost"})


def test_two_processes_read_disjoint_shards_and_build_one_global_batch(tmp_path):
    data_dir, out_dir = tmp_path / "data", tmp_path / "out"
    out_dir.mkdir()
    for name in ("viola", "jaco_play"):
        fixtures.write_fixture(name, data_dir, num_episodes=3, seed=1)
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    result = subprocess.run(
        ["bash", str(ROOT / "launch" / "local_multihost.sh"), "2", "--devices-per-process", "4", "--",
         sys.executable, str(ROOT / "tests" / "multihost_worker.py"), str(data_dir), str(out_dir)],
        env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    seen = [json.loads((out_dir / f"process_{i}.json").read_text()) for i in range(2)]
    for i, s in enumerate(seen):
        assert (s["process_index"], s["process_count"]) == (i, 2)
        assert (s["local_devices"], s["global_devices"]) == (4, 8)
        assert s["global_shape"] == [8, 96]
        # This process's devices hold exactly the rows it read.
        assert s["addressable_tokens"] == s["local_tokens"]
    # The cross-process reduction saw both hosts' rows.
    total = seen[0]["local_token_sum"] + seen[1]["local_token_sum"]
    assert seen[0]["global_token_sum"] == seen[1]["global_token_sum"] == total
    # The shards interleave one stream: process i reads positions i, i+2, ... of the single-process pipeline.
    whole = pipeline.build_pipeline(pipeline.PipelineConfig(
        datasets=("viola", "jaco_play"), data_dir=str(data_dir), stage="finetune", batch_size=4, seq_len=96,
        augment=False, log_every_s=3600.0), process_index=0, process_count=1)
    for i, s in enumerate(seen):
        assert s["rows"] == [[int(v) for v in whole.rows[2 * k + i]] for k in range(len(s["rows"]))]
