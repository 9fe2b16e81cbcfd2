"""One process of the two-process data test (tests/test_multihost.py), started by launch/local_multihost.sh.

It joins the process group, builds this host's shard of the pipeline, turns its batch into a global array on a
mesh over every device of every process, runs one jitted reduction across the processes, and writes what it saw.
"""

import json
import sys

from motionvla_jax.parallel import distributed

process_index, process_count = distributed.initialize()

import jax  # noqa: E402  (after the process group is joined)
import numpy as np  # noqa: E402

from motionvla_jax.data import pipeline, sharding  # noqa: E402
from motionvla_jax.parallel.mesh import make_mesh  # noqa: E402

data_dir, out_dir = sys.argv[1], sys.argv[2]
config = pipeline.PipelineConfig(datasets=("viola", "jaco_play"), data_dir=data_dir, stage="finetune",
                                 batch_size=4, seq_len=96, augment=False, log_every_s=3600.0)
pipe = pipeline.build_pipeline(config)  # process index and count come from jax
local = next(iter(pipe))
mesh = make_mesh((-1,), ("data",))
global_batch = sharding.to_global(local, mesh)
token_total = int(jax.jit(lambda t: t.astype(np.int64).sum())(global_batch.tokens))
rows = [[int(v) for v in pipe.rows[k]] for k in range(4 * 3)]
with open(f"{out_dir}/process_{process_index}.json", "w") as f:
    json.dump({
        "process_index": process_index, "process_count": process_count,
        "local_devices": jax.local_device_count(), "global_devices": jax.device_count(),
        "global_shape": list(global_batch.tokens.shape), "local_token_sum": int(local.tokens.astype(np.int64).sum()),
        "global_token_sum": token_total, "rows": rows,
        "local_tokens": local.tokens.tolist(),
        "addressable_tokens": np.concatenate([np.asarray(s.data) for s in global_batch.tokens.addressable_shards])
        .tolist(),
    }, f)
print(f"process {process_index}/{process_count}: global batch {global_batch.tokens.shape}, token sum {token_total}")
