"""Joining a multi-process (multi-host) JAX job.

On TPU pods and SLURM/Kubernetes GPU clusters ``jax.distributed.initialize()`` finds the coordinator by itself.
Elsewhere (CPU smoke tests, hand-launched GPU hosts) the launcher passes it in three environment variables,
which ``launch/local_multihost.sh`` sets for each process it starts:

    MOTIONVLA_COORDINATOR=host:port  MOTIONVLA_NUM_PROCESSES=N  MOTIONVLA_PROCESS_ID=i

Joining fails fast and says why: if a peer never joins (or the coordinator never comes up), every process gives up
after ``MOTIONVLA_INIT_TIMEOUT_S`` seconds (default 60, jax's own default is 300) with one line naming the
coordinator, the processes that did not join (as far as this process can know: on process 0 of two it is process 1;
a non-coordinator probes the coordinator's port, so "never came up" and "a peer is missing" are told apart) and the
timeout, and exits with status ``EXIT_GROUP_NOT_FORMED`` = 75 (sysexits' EX_TEMPFAIL: nothing is wrong with the
run, start the job again). jax itself would abort the process (SIGABRT, status 134, a C++ stack trace) once its own
deadline passes, and it blocks the main thread inside C++ while it waits, so a watchdog thread prints the line and
ends the process first (jax is given ``JAX_GRACE_S`` more). A coordinator host that does not resolve, or a
coordinator port already in use on process 0, is one ``DistributedConfigError`` line before jax is called.
``launch/local_multihost.sh`` also stops the other processes as soon as one exits non-zero.
"""

from __future__ import annotations

import os
import socket
import sys
import threading
from collections.abc import Mapping

ENV_COORDINATOR = "MOTIONVLA_COORDINATOR"
ENV_NUM_PROCESSES = "MOTIONVLA_NUM_PROCESSES"
ENV_PROCESS_ID = "MOTIONVLA_PROCESS_ID"
ENV_INIT_TIMEOUT = "MOTIONVLA_INIT_TIMEOUT_S"
DEFAULT_INIT_TIMEOUT_S = 60
EXIT_GROUP_NOT_FORMED = 75  # the process group did not form in time (sysexits EX_TEMPFAIL)
JAX_GRACE_S = 30  # jax's own join deadline is this much later than ours, so ours reports first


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


def check_coordinator(coordinator: str, process_id: int) -> None:
    """Before jax is called: the coordinator's host resolves, and on process 0 (which serves it) its port is free.
    ``DistributedConfigError`` naming the coordinator otherwise."""
    host, _, port = coordinator.rpartition(":")
    host = host.strip("[]")
    try:
        port_number = int(port)
        if not 0 < port_number < 65536:
            raise ValueError
    except ValueError:
        raise DistributedConfigError(f"{ENV_COORDINATOR}={coordinator}: the port must be a number in [1, 65535]") \
            from None
    try:
        socket.getaddrinfo(host, port_number, type=socket.SOCK_STREAM)
    except socket.gaierror as err:
        raise DistributedConfigError(f"{ENV_COORDINATOR}={coordinator}: host {host!r} does not resolve "
                                     f"({err.strerror or err})") from None
    if process_id != 0:
        return
    for family, address in ((socket.AF_INET6, "::"), (socket.AF_INET, "0.0.0.0")):  # jax serves on [::]:port
        try:
            probe = socket.socket(family, socket.SOCK_STREAM)
        except OSError:
            continue
        with probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                probe.bind((address, port_number))
            except OSError as err:
                raise DistributedConfigError(
                    f"{ENV_COORDINATOR}={coordinator}: process 0 serves the coordinator but port {port_number} cannot "
                    f"be bound here ({err.strerror or err}); another job may hold it: pick another port") from None
        return


def _probe(coordinator: str, timeout_s: float = 2.0) -> str | None:
    """None if the coordinator's port accepts a TCP connection, else why not."""
    host, _, port = coordinator.rpartition(":")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
            return None
    except OSError as err:
        return err.strerror or type(err).__name__


def _processes(ids: list[int]) -> str:
    if len(ids) == 1:
        return f"process {ids[0]}"
    if ids == list(range(ids[0], ids[-1] + 1)) and len(ids) > 3:
        return f"one or more of processes {ids[0]}..{ids[-1]}"
    return "one or more of processes " + ", ".join(map(str, ids))


def not_formed_message(coordinator: str, num: int, pid: int, timeout: int, *, probe=_probe) -> str:
    """The one line for a group that did not form: who waited, for whom (as far as this process knows), how long."""
    waited = f"process {pid} of {num} waited {timeout} s ({ENV_INIT_TIMEOUT})"
    if pid == 0:
        missing = _processes(list(range(1, num)))
        return (f"the process group did not form: {waited} as coordinator {coordinator}; {missing} did not join "
                f"(died, never started, or cannot reach {coordinator}); raise {ENV_INIT_TIMEOUT} for slow starts")
    reason = probe(coordinator)
    if reason is not None:
        return (f"the process group did not form: {waited} for coordinator {coordinator}, which does not answer "
                f"({reason}): process 0 never came up, died, or listens elsewhere")
    others = [i for i in range(1, num) if i != pid]
    missing = _processes(others) if others else "a process"
    return (f"the process group did not form: {waited}; coordinator {coordinator} is up, so {missing} did not join "
            f"(died or never started); raise {ENV_INIT_TIMEOUT} for slow starts")


def _report_and_exit(line: str) -> None:
    print(f"motionvla: error: {line} (exit status {EXIT_GROUP_NOT_FORMED})", file=sys.stderr, flush=True)
    os._exit(EXIT_GROUP_NOT_FORMED)  # jax's threads would abort the process on the way out of a normal exit


class _Watchdog:
    """Prints the not-formed line and exits once ``timeout`` seconds pass before ``done()``."""

    def __init__(self, timeout: float, message):
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._watch, args=(timeout, message), name="motionvla-join-watchdog",
                                        daemon=True)

    def _watch(self, timeout, message):
        if not self._done.wait(timeout):
            _report_and_exit(message())

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._done.set()


def initialize(env: Mapping[str, str] | None = None, *, auto_detect: bool = False,
               timeout_s: int | None = None) -> tuple[int, int]:
    """Join the process group; returns (process_index, process_count).

    With the MOTIONVLA_* variables set, the group they describe is joined (CPU processes also get gloo
    collectives so jitted code can run across them). Without them, a single process is assumed unless
    ``auto_detect`` asks jax to discover a cluster (TPU pod, SLURM, Kubernetes). ``timeout_s`` (default
    ``MOTIONVLA_INIT_TIMEOUT_S`` or 60) bounds the wait for the peers: past it the process prints one line (see the
    module docstring) and exits with ``EXIT_GROUP_NOT_FORMED``.
    """
    import jax

    group = process_group_from_env(env)
    timeout = int(timeout_s) if timeout_s is not None else init_timeout_from_env(env)
    if timeout < 1:
        raise DistributedConfigError(f"timeout_s must be >= 1, got {timeout}")
    if group is None and not auto_detect:
        return jax.process_index(), jax.process_count()
    kwargs = {"initialization_timeout": timeout + JAX_GRACE_S}
    if group is not None:
        coordinator, num, pid = group
        check_coordinator(coordinator, pid)
        if jax.config.jax_platforms in (None, "", "cpu"):
            jax.config.update("jax_cpu_collectives_implementation", "gloo")
        kwargs.update(coordinator_address=coordinator, num_processes=num, process_id=pid)
        where = f"process {pid} of {num} at coordinator {coordinator}"
        message = lambda: not_formed_message(coordinator, num, pid, timeout)  # noqa: E731
    else:
        where = "auto-detected cluster"
        message = lambda: (f"the process group did not form: this process of the {where} waited {timeout} s "  # noqa: E731
                           f"({ENV_INIT_TIMEOUT}) for its peers (died, never started, or cannot reach the coordinator)")
    print(f"joining the process group: {where}, waiting at most {timeout} s for all peers ({ENV_INIT_TIMEOUT})",
          file=sys.stderr, flush=True)
    with _Watchdog(timeout, message):
        try:
            jax.distributed.initialize(**kwargs)
        except Exception as err:  # noqa: BLE001 - jax raises XlaRuntimeError/RuntimeError for a missing peer
            text = str(err)
            if "DEADLINE_EXCEEDED" in text or "timed out" in text.lower() or "UNAVAILABLE" in text:
                _report_and_exit(f"{message()}: {text.splitlines()[0][:200]}")
            raise
    return jax.process_index(), jax.process_count()
