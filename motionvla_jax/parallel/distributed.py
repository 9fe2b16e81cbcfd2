"""Joining a multi-process (multi-host) JAX job.

On TPU pods and SLURM/Kubernetes GPU clusters ``jax.distributed.initialize()`` finds the coordinator by itself.
Elsewhere (CPU smoke tests, hand-launched GPU hosts) the launcher passes it in three environment variables,
which ``launch/local_multihost.sh`` sets for each process it starts:

    MOTIONVLA_COORDINATOR=host:port  MOTIONVLA_NUM_PROCESSES=N  MOTIONVLA_PROCESS_ID=i

Joining fails fast: if a peer dies before it joins, the others give up after ``MOTIONVLA_INIT_TIMEOUT_S`` seconds
(default 60, jax's own default is 300) with an error that names the coordinator and the group, instead of
waiting out jax's long default. ``launch/local_multihost.sh`` also stops the other processes as soon as one
exits non-zero.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping

ENV_COORDINATOR = "MOTIONVLA_COORDINATOR"
ENV_NUM_PROCESSES = "MOTIONVLA_NUM_PROCESSES"
ENV_PROCESS_ID = "MOTIONVLA_PROCESS_ID"
ENV_INIT_TIMEOUT = "MOTIONVLA_INIT_TIMEOUT_S"
DEFAULT_INIT_TIMEOUT_S = 60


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


def init_timeout_from_env(env: Mapping[str, str] | None = None) -> int:
    """Seconds to wait for all peers to join: ``MOTIONVLA_INIT_TIMEOUT_S`` (a positive integer) or the default."""
    env = os.environ if env is None else env
    text = env.get(ENV_INIT_TIMEOUT)
    if not text:
        return DEFAULT_INIT_TIMEOUT_S
    try:
        value = int(text)
    except ValueError:
        raise DistributedConfigError(f"{ENV_INIT_TIMEOUT} must be a whole number of seconds, got {text!r}") from None
    if value < 1:
        raise DistributedConfigError(f"{ENV_INIT_TIMEOUT} must be >= 1, got {value}")
    return value


class DistributedInitError(RuntimeError):
    """The process group could not be joined in time (a peer died or never started)."""


def initialize(env: Mapping[str, str] | None = None, *, auto_detect: bool = False,
               timeout_s: int | None = None) -> tuple[int, int]:
    """Join the process group; returns (process_index, process_count).

    With the MOTIONVLA_* variables set, the group they describe is joined (CPU processes also get gloo
    collectives so jitted code can run across them). Without them, a single process is assumed unless
    ``auto_detect`` asks jax to discover a cluster (TPU pod, SLURM, Kubernetes). ``timeout_s`` (default
    ``MOTIONVLA_INIT_TIMEOUT_S`` or 60) bounds the wait for the peers.
    """
    import jax

    group = process_group_from_env(env)
    timeout = int(timeout_s) if timeout_s is not None else init_timeout_from_env(env)
    if timeout < 1:
        raise DistributedConfigError(f"timeout_s must be >= 1, got {timeout}")
    if group is None and not auto_detect:
        return jax.process_index(), jax.process_count()
    kwargs = {"initialization_timeout": timeout}
    if group is not None:
        coordinator, num, pid = group
        if jax.config.jax_platforms in (None, "", "cpu"):
            jax.config.update("jax_cpu_collectives_implementation", "gloo")
        kwargs.update(coordinator_address=coordinator, num_processes=num, process_id=pid)
        where = f"process {pid} of {num} at coordinator {coordinator}"
    else:
        where = "auto-detected cluster"
    # jax aborts the process (no Python exception) when the deadline passes; this line says what was awaited.
    print(f"joining the process group: {where}, waiting at most {timeout} s for all peers ({ENV_INIT_TIMEOUT})",
          file=sys.stderr, flush=True)
    try:
        jax.distributed.initialize(**kwargs)
    except Exception as err:  # noqa: BLE001 - jax raises XlaRuntimeError/RuntimeError for a missing peer
        if "DEADLINE_EXCEEDED" in str(err) or "timed out" in str(err).lower() or "Barrier" in str(err):
            raise DistributedInitError(f"{where}: not all processes joined within {timeout} s (a peer died or "
                                       f"never started; raise {ENV_INIT_TIMEOUT} for slow starts): "
                                       f"{str(err).splitlines()[0][:300]}") from None
        raise
    return jax.process_index(), jax.process_count()
