#!/usr/bin/env bash
# Start N processes of one JAX job on this machine, each told its place through MOTIONVLA_* variables
# (read by motionvla_jax.parallel.distributed.initialize). For CPU smoke tests of multi-host code paths and
# for hand-launched GPU hosts; on TPU pods and SLURM clusters jax finds its peers by itself.
#
#   launch/local_multihost.sh N [--devices-per-process D] [--port P] -- python -m your.module args...
#
# Each process's output is prefixed with [i]. When one process exits non-zero the others are stopped at once and
# the script exits with that status. Status 75 means the process group did not form within MOTIONVLA_INIT_TIMEOUT_S
# (a peer or the coordinator never joined; the process's one error line names which): start the job again.
set -euo pipefail

usage() { echo "usage: $0 N [--devices-per-process D] [--port P] -- command..." >&2; exit 2; }
[ $# -ge 1 ] || usage
num=$1; shift
[[ "$num" =~ ^[1-9][0-9]*$ ]] || { echo "N must be a positive integer, got '$num'" >&2; exit 2; }
devices=""; port=""
while [ $# -gt 0 ] && [ "$1" != "--" ]; do
  case "$1" in
    --devices-per-process) devices=$2; shift 2 ;;
    --port) port=$2; shift 2 ;;
    *) usage ;;
  esac
done
[ "${1:-}" = "--" ] || usage
shift
[ $# -ge 1 ] || usage
if [ -z "$port" ]; then
  port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
fi

# Each process runs in its own process group (job control), so stopping one stops its command and its output
# filter together.
set -m
pids=()
stop_all() {
  for pid in "${pids[@]}"; do kill -TERM -- "-$pid" 2>/dev/null || true; done
}
trap 'stop_all; exit 130' INT TERM
for ((i = 0; i < num; i++)); do
  (
    export MOTIONVLA_COORDINATOR="127.0.0.1:$port" MOTIONVLA_NUM_PROCESSES="$num" MOTIONVLA_PROCESS_ID="$i"
    if [ -n "$devices" ]; then
      export JAX_PLATFORMS=cpu XLA_FLAGS="${XLA_FLAGS:-} --xla_force_host_platform_device_count=$devices"
    fi
    "$@" 2>&1 | sed -u "s/^/[$i] /"
    exit "${PIPESTATUS[0]}"
  ) &
  pids+=($!)
done
set +m  # the process groups stay; no job-status chatter when the others are stopped
# Fail fast: the first process that exits non-zero stops the others (they would otherwise wait for it in
# jax.distributed.initialize or in a collective until a long timeout).
status=0
for ((left = num; left > 0; left--)); do
  if wait -n; then rc=0; else rc=$?; fi
  if [ "$rc" -ne 0 ] && [ "$status" -eq 0 ]; then
    status=$rc
    why=""
    [ "$rc" -eq 75 ] && why=" (the process group did not form in time)"
    echo "local_multihost: a process exited with status $rc$why; stopping the others" >&2
    stop_all
  fi
done
exit "$status"
