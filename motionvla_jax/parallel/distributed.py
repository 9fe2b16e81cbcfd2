"""Joining a multi-process (multi-host) JAX job.

On TPU pods and SLURM/Kubernetes GPU clusters ``jax.distributed.initialize()`` finds the coordinator by itself.
Elsewhere (CPU smoke tests, hand-launched GPU hosts) the launcher passes it in three environment variables,
which ``launch/local_multihost.sh`` sets for each process it starts:

    MOTIONVLA_COORDINATOR=host:port  MOTIONVLA_NUM_PROCESSES=N  MOTIONVLA_PROCESS_ID=i
"""

from __future__ import annotations

import os
from collections.abc import Mapping

ENV_COORDINATOR = "MOTIONVLA_COORDINATOR"
ENV_NUM_PROCESSES = "MOTIONVLA_NUM_PROCESSES"
ENV_PROCESS_ID = "MOTIONVLA_PROCESS_ID"


class DistributedConfigError(ValueError):
    """The launcher's environment does not describe a valid process group."""


def process_group_from_env(env: Mapping[str, str] | None = None) -> tuple[str, int, int] | None:
    """(coordinator, num_processes, process_id) from the MOTIONVLA_* variables, or None when they are unset."""
    env = os.environ if env is None else env
    names = (ENV_COORDINATOR, ENV_NUM_PROCESSES, ENV_PROCESS_ID)
    present = [name for name in names if env.get(name)]
    if not present:
        return None
    if len(present) != len(names):
        missing = sorted(set(names) - set(present))
        raise DistributedConfigError(f"{', '.join(present)} set but {', '.join(missing)} missing")
    coordinator = env[ENV_COORDINATOR]
    if ":" not in coordinator:
        raise DistributedConfigError(f"{ENV_COORDINATOR} must be host:port, got {coordinator!r}")
    try:
        num, pid = int(env[ENV_NUM_PROCESSES]), int(env[ENV_PROCESS_ID])
    except ValueError as err:
        raise DistributedConfigError(f"{ENV_NUM_PROCESSES} and {ENV_PROCESS_ID} must be integers: {err}") from None
    if num < 1 or not 0 <= pid < num:
        raise DistributedConfigError(f"{ENV_PROCESS_ID}={pid} must be in [0, {ENV_NUM_PROCESSES}={num})")
    return coordinator, num, pid


def initialize(env: Mapping[str, str] | None = None, *, auto_detect: bool = False) -> tuple[int, int]:
    """Join the process group; returns (process_index, process_count).

    With the MOTIONVLA_* variables set, the group they describe is joined (CPU processes also get gloo
    collectives so jitted code can run across them). Without them, a single process is assumed unless
    ``auto_detect`` asks jax to discover a cluster (TPU pod, SLURM, Kubernetes).
    """
    import jax

    group = process_group_from_env(env)
    if group is not None:
        coordinator, num, pid = group
        if jax.config.jax_platforms in (None, "", "cpu"):
            jax.config.update("jax_cpu_collectives_implementation", "gloo")
        jax.distributed.initialize(coordinator_address=coordinator, num_processes=num, process_id=pid)
    elif auto_detect:
        jax.distributed.initialize()
    return jax.process_index(), jax.process_count()
