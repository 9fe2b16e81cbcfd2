"""SLURM for real: Debian's slurm-wlm (slurmctld + slurmd) and munge run a one-node cluster inside the test machine.

``launch/slurm.sbatch`` trains the tiny model with 2 tasks (2 JAX processes on CPU). Once training is under way the
test shortens the job's time limit with ``scontrol update`` so that the limit is a minute or two away and SLURM's
warning (``--signal=B:USR1@120``) is due: the job saves at its next step, requeues itself, is started again by
SLURM, resumes and finishes with the same losses as an uninterrupted run. The uninterrupted run comes from
``motionvla sweep --launcher slurm`` over two learning rates (one of them the requeued run's), submitted to the same
cluster at the same time; each sweep job finishes with its own workdir and metrics.

The daemons run as root without systemd: the fixture writes slurm.conf and cgroup.conf into a temporary directory
(proctrack/linuxproc and task/none: nothing is confined), starts munged, slurmctld and slurmd in the foreground as
its own child processes and stops them afterwards. Skipped, with the reason, where the packages are not installed
(``.ci/run`` installs them) or the test does not run as root.
"""

import contextlib
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from motionvla_jax.data import fixtures
from motionvla_jax.train.metrics import latest_rows, read_metrics

ROOT = Path(__file__).resolve().parents[1]
PROGRAMS = ("munged", "slurmctld", "slurmd", "sbatch", "scontrol", "squeue", "sinfo")
PRESET = "tiny-finetune-libero_spatial"
STEPS = 14
LRS = ("0.01", "0.005")  # 0.01: the preset's own, the requeued run's


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _missing() -> str | None:
    absent = [p for p in PROGRAMS if shutil.which(p) is None and not Path("/usr/sbin", p).exists()]
    if absent:
        return f"SLURM packages not installed ({', '.join(absent)} missing; .ci/run installs slurm-wlm and munge)"
    if os.geteuid() != 0:
        return "the one-node SLURM cluster runs its daemons as root; this test is not root"
    return None


def _conf(d: Path, host: str) -> str:
    return "\n".join([
        "ClusterName=motionvla-ci", f"SlurmctldHost={host}(127.0.0.1)", "SlurmUser=root", "SlurmdUser=root",
        f"SlurmctldPort={_free_port()}", f"SlurmdPort={_free_port()}", "AuthType=auth/munge", "CredType=cred/munge",
        # cred_expire: a requeued job waits this long (+1 s) before it may start again (default 120 s)
        f"AuthInfo=socket={d}/munge/munge.socket,cred_expire=5",
        f"StateSaveLocation={d}/state", f"SlurmdSpoolDir={d}/spool", f"SlurmctldPidFile={d}/slurmctld.pid",
        f"SlurmdPidFile={d}/slurmd.pid", f"SlurmctldLogFile={d}/slurmctld.log", f"SlurmdLogFile={d}/slurmd.log",
        "ProctrackType=proctrack/linuxproc", "TaskPlugin=task/none", "JobAcctGatherType=jobacct_gather/none",
        "AccountingStorageType=accounting_storage/none", "SchedulerType=sched/backfill",
        "SchedulerParameters=bf_interval=1,sched_interval=2",  # a requeued job is started within seconds
        "SelectType=select/cons_tres", "SelectTypeParameters=CR_Core",
        "MpiDefault=none", "ReturnToService=2", "SlurmdParameters=config_overrides", "KillWait=30", "MinJobAge=600",
        "MailProg=/bin/true",
        # 8 CPUs on a smaller machine (config_overrides): the three 2-task jobs run at the same time
        f"NodeName={host} NodeAddr=127.0.0.1 CPUs=8 State=UNKNOWN",
        "PartitionName=ci Nodes=ALL Default=YES MaxTime=INFINITE State=UP", ""])


def _cgroup_conf() -> str:
    # slurmd loads a cgroup plugin even when nothing is confined; match the machine's hierarchy.
    plugin = "cgroup/v2" if Path("/sys/fs/cgroup/cgroup.controllers").exists() else "cgroup/v1"
    return f"CgroupPlugin={plugin}\nCgroupMountpoint=/sys/fs/cgroup\nConstrainCores=no\nConstrainRAMSpace=no\n"


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    reason = _missing()
    if reason:
        pytest.skip(reason)
    d = tmp_path_factory.mktemp("slurm")
    for sub in ("munge", "state", "spool"):
        (d / sub).mkdir()
    (d / "munge").chmod(0o700)
    key = d / "munge" / "munge.key"
    key.write_bytes(os.urandom(128))
    key.chmod(0o600)
    host = socket.gethostname().split(".")[0]
    (d / "slurm.conf").write_text(_conf(d, host))
    (d / "cgroup.conf").write_text(_cgroup_conf())
    env = {**os.environ, "SLURM_CONF": str(d / "slurm.conf")}
    daemons = []
    try:
        for argv in (["munged", "-F", "--force", f"--socket={d}/munge/munge.socket", f"--key-file={key}",
                      f"--log-file={d}/munged.log", f"--pid-file={d}/munge/munged.pid",
                      f"--seed-file={d}/munge/seed"],
                     ["slurmctld", "-D", "-i", "-f", str(d / "slurm.conf")],
                     ["slurmd", "-D", "-f", str(d / "slurm.conf")]):
            daemons.append(subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                            start_new_session=True))
            time.sleep(0.5)
        deadline = time.monotonic() + 60
        while True:
            state = subprocess.run(["sinfo", "-h", "-o", "%T"], env=env, capture_output=True, text=True).stdout
            if state.strip() == "idle":
                break
            dead = [p.args[0] for p in daemons if p.poll() is not None]
            if dead or time.monotonic() > deadline:
                logs = "".join(f"\n--- {f.name}\n" + f.read_text()[-1500:] for f in sorted(d.glob("*.log")))
                pytest.fail(f"the SLURM cluster did not come up (exited: {dead}, sinfo: {state!r}){logs}")
            time.sleep(0.5)
        yield env, d
    finally:
        # Jobs first (SIGKILL: a training process would otherwise finish its step and save), while slurmd still
        # runs to deliver it; then the daemons.
        if len(daemons) == 3 and daemons[-1].poll() is None:
            listed = subprocess.run(["scontrol", "listpids"], env=env, capture_output=True, text=True).stdout
            for pid in (int(row.split()[0]) for row in listed.splitlines() if row.split()[:1] and
                        row.split()[0].isdigit()):
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.kill(pid, signal.SIGKILL)  # the jobs' own processes (slurmd lists them)
            subprocess.run(["scancel", "-u", "root"], env=env, capture_output=True)
            deadline = time.monotonic() + 40
            while time.monotonic() < deadline and subprocess.run(
                    ["squeue", "-h", "-t", "R,CG,PD"], env=env, capture_output=True, text=True).stdout.strip():
                time.sleep(0.5)
        for process in reversed(daemons):
            if process.poll() is None:
                process.send_signal(signal.SIGTERM)
                try:
                    process.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    process.kill()
                    process.wait()


def _job(env, job_id: str) -> dict[str, str]:
    text = subprocess.run(["scontrol", "show", "job", job_id], env=env, capture_output=True, text=True).stdout
    return dict(re.findall(r"(\w+)=(\S*)", text))


def _wait(what: str, condition, timeout: float, logs: list[Path]):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.5)
    files = [f for p in logs for f in (sorted(p.glob("slurm-*.out")) if p.is_dir() else [p]) if f.exists()]
    tails = "".join(f"\n--- {f}\n" + f.read_text()[-3000:] for f in files)
    pytest.fail(f"timed out after {timeout:.0f} s waiting for {what}{tails}")


def _losses(workdir: Path) -> list[tuple[int, float]]:
    if not (workdir / "metrics.jsonl").exists():
        return []
    return [(r["step"], r["loss"]) for r in latest_rows(read_metrics(workdir))]


def test_requeue_at_the_time_limit_and_a_sweep_of_jobs(cluster, tmp_path):
    env, slurm_dir = cluster
    data_dir = tmp_path / "rlds"
    fixtures.write_fixture("libero_spatial_no_noops", data_dir, num_episodes=4, seed=5)
    # Two CPU processes of one device each; one compilation cache for all jobs (they compile the same programs).
    job_env = {k: v for k, v in env.items() if k != "XLA_FLAGS"}
    job_env.update(JAX_PLATFORMS="cpu", MOTIONVLA_VENV=sys.prefix, JAX_COMPILATION_CACHE_DIR=str(tmp_path / "jit"),
                   JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0", MOTIONVLA_INIT_TIMEOUT_S="120")
    cpu = ["--ntasks-per-node=2", "--gpus-per-node=0", "--cpus-per-task=1", "--time=30"]
    train = ["--data-dir", str(data_dir), "--steps", str(STEPS), "--log.no-progress", "--save-every", "1000"]

    workdir = tmp_path / "requeued"
    workdir.mkdir()
    out = subprocess.run(["sbatch", "--parsable", f"--output={workdir}/slurm-%j.out", *cpu,
                          str(ROOT / "launch" / "slurm.sbatch"), "train", PRESET, "--workdir", str(workdir), *train],
                         env=job_env, capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    job = out.stdout.strip().split(";")[0]
    log = workdir / f"slurm-{job}.out"

    # Under way (a first metrics row, the programs compiled into the shared cache): the sweep's jobs start now, and
    # the requeued job's time limit comes close, so that the warning is due at once.
    logs = [log, slurm_dir / "slurmctld.log"]
    _wait("the first training step of the job", lambda: len(_losses(workdir)) >= 1, 1200, logs)
    root = tmp_path / "sweep"
    sweep = subprocess.run([sys.executable, "-m", "motionvla_jax.cli", "sweep", "{size}-finetune-libero_spatial",
                            "--sizes", "tiny", "--launcher", "slurm", "--root", str(root),
                            f"--values=optim.lr={','.join(LRS)}", f"--slurm-args={' '.join(cpu)}", *train],
                           env=job_env, capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert sweep.returncode == 0, sweep.stdout + sweep.stderr
    assert sweep.stdout.count("Submitted batch job") == len(LRS), sweep.stdout
    runs = {lr: root / PRESET / f"optim.lr={lr}" for lr in LRS}
    logs += [root / PRESET / f"optim.lr={lr}" for lr in LRS]
    info = _job(env, job)
    elapsed = sum(int(x) * m for x, m in zip(reversed(re.split("[:-]", info["RunTime"])), (1, 60, 3600, 86400)))
    subprocess.run(["scontrol", "update", f"JobId={job}", f"TimeLimit={elapsed // 60 + 2}"], env=env, check=True)
    # The warning, the save, the requeue: SLURM counts a restart; the requeued job gets its long limit back.
    _wait("the job to requeue itself", lambda: int(_job(env, job).get("Restarts", 0)) >= 1, 300, logs)
    subprocess.run(["scontrol", "update", f"JobId={job}", "TimeLimit=30"], env=env, check=True)
    _wait("the requeued job to finish", lambda: _job(env, job).get("JobState") in ("COMPLETED", "FAILED"), 400, logs)
    text = log.read_text()
    assert _job(env, job)["JobState"] == "COMPLETED", text[-4000:]
    assert "USR1" in text and f"requeueing job {job}" in text and "restart 1" in text, text[-4000:]
    saved = [int(s) for s in re.findall(r"SIGTERM: saved step (\d+)", text)]
    resumed = [int(s) for s in re.findall(r"resumed .* at step (\d+)", text)]
    assert saved and 0 < saved[0] < STEPS and resumed and resumed[0] == saved[0], text[-4000:]

    # The sweep's jobs: each its own workdir and metrics, all steps.
    _wait("the sweep's jobs to finish",
          lambda: all(len(_losses(run)) == STEPS for run in runs.values())
          and not subprocess.run(["squeue", "-h"], env=env, capture_output=True, text=True).stdout.strip(), 400, logs)
    for lr, run in runs.items():
        saved_config = json.loads((run / "config.json").read_text())
        assert saved_config["optim"]["lr"] == float(lr) and saved_config["steps"] == STEPS
    uninterrupted = _losses(runs[LRS[0]])
    assert [s for s, _ in uninterrupted] == list(range(1, STEPS + 1))
    assert _losses(runs[LRS[1]]) != uninterrupted  # the other learning rate trained differently
    # Saved at the warning, requeued, resumed: the same losses as the run that was never stopped.
    for (step, a), (other, b) in zip(_losses(workdir), uninterrupted, strict=True):
        assert step == other and a == pytest.approx(b, abs=1e-6), (step, a, b)


def test_sweep_over_values_prints_one_job_per_point_and_refuses_bad_specs(capsys, tmp_path):
    """Without a cluster: the commands `--values` and `--slurm-args` produce (what the cluster test submits)."""
    from motionvla_jax import cli

    code = cli.main(["sweep", "{size}-finetune-libero_spatial", "--sizes", "tiny,0.5b", "--launcher", "slurm",
                     "--root", str(tmp_path), "--values", "optim.lr=1e-3,2e-3", "--values=steps=5,7",
                     "--slurm-args=--time=5 --gpus-per-node=0", "--dry-run", "--data-dir", "/d"])
    out = capsys.readouterr().out
    commands = [line for line in out.splitlines() if line.startswith("sbatch")]
    assert code == 0 and len(commands) == 2 * 2 * 2  # sizes x learning rates x step counts
    first = commands[0]
    workdir = tmp_path / "tiny-finetune-libero_spatial" / "optim.lr=1e-3,steps=5"
    assert f"--output={workdir}/slurm-%j.out --time=5 --gpus-per-node=0 " in first
    assert first.endswith(f"train tiny-finetune-libero_spatial --workdir {workdir} --data-dir /d --optim.lr 1e-3 "
                          f"--steps 5")
    for bad, message in (("optim.lr", "expected PATH=V1,V2"), ("optim.lr=", "expected PATH=V1,V2"),
                         ("optim.lr=-1", "optim.lr")):
        code = cli.main(["sweep", "{size}-finetune-libero_spatial", "--sizes", "tiny", "--root", str(tmp_path),
                         "--values", bad, "--dry-run"])
        err = capsys.readouterr().err
        assert code != 0 and message in err, (bad, err)
