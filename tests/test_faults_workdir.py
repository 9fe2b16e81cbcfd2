"""One workdir, one run, and a process group that does not form (docs/faults.md): a busy workdir, a resume under
another config, a damaged newest checkpoint that a resume falls back past, a missing multi-host peer. Each fault is
built here: a real lock holder, a real run's workdir, zeroed checkpoint blobs, a process group missing a member."""

import dataclasses
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from motionvla_jax import cli
from motionvla_jax.data import fixtures
from motionvla_jax.parallel import distributed
from motionvla_jax.train import presets
from motionvla_jax.train.loop import train
from motionvla_jax.train.metrics import latest_rows, read_metrics
from motionvla_jax.train.workdir import ResumeMismatchError, WorkdirLock, check_resume, resume_conflicts

NAME = "tiny-finetune-libero_spatial"
DATASET = "libero_spatial_no_noops"


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("rlds")
    fixtures.write_fixture(DATASET, root, num_episodes=3, seed=0, num_steps=(8, 10))
    return str(root)


def config(data_dir, steps, **changes):
    base = presets.get(NAME)
    return base.replace(data=dataclasses.replace(base.data, data_dir=data_dir), steps=steps,
                        checkpoint=dataclasses.replace(base.checkpoint, every=1, keep=3, async_save=False),
                        log=dataclasses.replace(base.log, every=1, progress=False, tensorboard=False), **changes)


def error_line(capsys, argv) -> str:
    code = cli.main([str(a) for a in argv])
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if ": error: " in line]
    assert code == 2 and "Traceback" not in err and len(lines) == 1, err
    return lines[0]


def _steps(workdir: Path) -> list[str]:
    return sorted(p.name for p in (workdir / "checkpoints").iterdir())


def test_a_second_run_on_a_busy_workdir_is_refused_naming_the_holder(data_dir, tmp_path, capsys):
    workdir = tmp_path / "run"
    workdir.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; from motionvla_jax.train.workdir import "
                               "WorkdirLock; WorkdirLock(sys.argv[1]).acquire(); print('held', flush=True); "
                               "time.sleep(600)", str(workdir)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        line = error_line(capsys, ["train", NAME, "--workdir", workdir, "--data-dir", data_dir, "--steps", 1])
        assert f"--workdir {workdir}: in use by another training run" in line
        assert f"pid {holder.pid} on host {socket.gethostname()}" in line
        assert not (workdir / "config.json").exists()  # refused before anything of the run was written
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait(30)
    with WorkdirLock(workdir):  # a killed holder leaves no stale lock
        with pytest.raises(ValueError, match=f"pid {os.getpid()}"):  # and a second holder is refused, in-process too
            WorkdirLock(workdir).acquire()


def test_resume_checks_allow_cadence_and_length_only(tmp_path):
    # A workdir whose earlier run wrote only config.json (it died before a metric or a checkpoint) starts afresh;
    # one with metrics of another config is refused.
    (tmp_path / "config.json").write_text(json.dumps(presets.get("tiny-pretrain-oxe7").to_dict()))
    check_resume(tmp_path, presets.get(NAME))
    (tmp_path / "metrics.jsonl").write_text('{"step": 1}\n')
    with pytest.raises(ResumeMismatchError, match="data.stage"):
        check_resume(tmp_path, presets.get(NAME))
    old = presets.get(NAME).to_dict()
    new = presets.get(NAME).replace(steps=99, log=dataclasses.replace(presets.get(NAME).log, every=3)).to_dict()
    assert resume_conflicts(old, new) == []
    other = presets.get("tiny-pretrain-oxe7").to_dict()
    conflicts = resume_conflicts(old, other)
    assert "name" in conflicts and "data.stage" in conflicts and "data.datasets" in conflicts
    assert not any(c.startswith(("steps", "log.", "checkpoint.")) for c in conflicts)


def test_another_config_is_refused_and_a_damaged_newest_step_is_set_aside(data_dir, compile_cache, tmp_path,
                                                                         capsys, caplog):
    workdir = tmp_path / "run"
    train(config(data_dir, 2), str(workdir))
    assert _steps(workdir) == ["1", "2"]
    # The checkpoint records what its frames looked like (policy metadata): read from the fixture's data.
    facts = json.loads((workdir / "checkpoints" / "2" / "assets" / "metadata").read_text())["observation"][DATASET]
    assert facts["render_size"] == [256, 256] and facts["jpeg_quality"] == 90 and facts["state_dim"] == 8

    # Another stage / learning rate on this workdir: one line naming the fields; nothing written.
    before = {p: p.read_bytes() for p in (workdir / "config.json", workdir / "metrics.jsonl")}
    line = error_line(capsys, ["train", NAME, "--workdir", workdir, "--data-dir", data_dir, "--steps", 4,
                               "--data.stage", "action_only", "--optim.lr", "0.5"])
    assert f"--workdir {workdir}: holds a run of another config" in line
    assert "data.stage (\"finetune\" -> \"action_only\")" in line and "optim.lr" in line and "nothing was written" in line
    with pytest.raises(ResumeMismatchError, match=r"data\.datasets .*name "):
        train(config(data_dir, 4, name="tiny-pretrain-oxe7").replace(
            data=dataclasses.replace(config(data_dir, 4).data, datasets=("jaco_play",))), str(workdir))
    assert {p: p.read_bytes() for p in before} == before and _steps(workdir) == ["1", "2"]
    # Without config.json the newest checkpoint's assets still say which run this is.
    bare = tmp_path / "bare"
    shutil.copytree(workdir, bare)
    (bare / "config.json").unlink()
    with pytest.raises(ResumeMismatchError, match=r"checkpoints/2/assets/metadata.*optim\.lr"):
        train(config(data_dir, 4, optim=dataclasses.replace(config(data_dir, 4).optim, lr=0.5)), str(bare))

    # Damage the newest step's arrays: the resume falls back to step 1, moves step 2 aside and trains on.
    blobs = [p for p in (workdir / "checkpoints" / "2" / "params" / "d").rglob("*") if p.is_file()]
    assert blobs
    for blob in blobs:  # the array data of the newest step
        blob.write_bytes(b"\0" * 16)
    caplog.clear()
    result = train(config(data_dir, 3), str(workdir))
    assert result.step == 3
    names = _steps(workdir)
    damaged = [n for n in names if n.startswith("2.damaged-")]
    assert [n for n in names if n.isdigit()] == ["1", "2", "3"] and len(damaged) == 1, names
    moved = [r.getMessage() for r in caplog.records if "moved aside" in r.getMessage()]
    assert len(moved) == 1 and f"checkpoints/{damaged[0]}" in moved[0] and "from step 1" in moved[0]
    assert [r["step"] for r in latest_rows(read_metrics(workdir))] == [1, 2, 3]
    assert train(config(data_dir, 3), str(workdir)).step == 3  # the rerun finds nothing left to do


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _join(pid: int, num: int, coordinator: str):
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "MOTIONVLA_COORDINATOR": coordinator,
           "MOTIONVLA_NUM_PROCESSES": str(num), "MOTIONVLA_PROCESS_ID": str(pid), "MOTIONVLA_INIT_TIMEOUT_S": "2"}
    return subprocess.Popen([sys.executable, "-c", "from motionvla_jax.parallel import distributed; "
                             "distributed.initialize()"], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def test_a_group_that_does_not_form_is_one_line_and_its_own_exit_status():
    coordinator = f"127.0.0.1:{_free_port()}"
    # Process 0 of 2 alone (its peer never starts), and process 1 of 3 alone (the coordinator never comes up).
    alone, orphan = _join(0, 2, coordinator), _join(1, 3, f"127.0.0.1:{_free_port()}")
    outputs = [proc.communicate(timeout=120) for proc in (alone, orphan)]
    for proc, (_, err) in zip((alone, orphan), outputs):
        lines = [line for line in err.splitlines() if ": error: " in line]
        assert proc.returncode == distributed.EXIT_GROUP_NOT_FORMED == 75, err
        assert len(lines) == 1 and "Check failure" not in err and "waited 2 s" in lines[0], err
    assert f"as coordinator {coordinator}; process 1 did not join" in outputs[0][1]
    assert "which does not answer (Connection refused): process 0 never came up" in outputs[1][1]


def test_a_bad_coordinator_is_refused_before_jax_is_called():
    with pytest.raises(distributed.DistributedConfigError, match="host 'no-such-host.invalid' does not resolve"):
        distributed.check_coordinator("no-such-host.invalid:1234", 1)
    with socket.socket() as taken:
        taken.bind(("0.0.0.0", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(distributed.DistributedConfigError, match=f"port {port} cannot be bound"):
            distributed.check_coordinator(f"127.0.0.1:{port}", 0)
        distributed.check_coordinator(f"127.0.0.1:{port}", 1)  # only process 0 serves it
    message = distributed.not_formed_message("10.0.0.1:99", 4, 2, 60, probe=lambda c: None)
    assert "coordinator 10.0.0.1:99 is up, so one or more of processes 1, 3 did not join" in message
    assert "one or more of processes 1..7" in distributed.not_formed_message("h:1", 8, 0, 5)
