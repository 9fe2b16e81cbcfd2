"""A new user's first runs: no library noise they cannot act on, a mistyped flag in one line with the flag it
meant, `--out` that must be a directory, a constant action dimension warned about once (and not at all where the
dataset declares it unused), a pipeline left unclosed at exit without a teardown traceback, and no stray
`Event loop is closed` after a damaged checkpoint."""

import gc
import io
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from motionvla_jax import cli
from motionvla_jax.cli_errors import dotted_flags, unknown_flag_line
from motionvla_jax.data import declared, fixtures, registry, skips, stats

# Lines the first-use run showed, none of which a user can act on.
NOISE = ("PyTorch was not found", "Given directory is read only", "CheckpointManagerOptions.read_only",
         "Unable to initialize backend", "INFO:absl", "Exception ignored", "Traceback", "q01 ~= q99",
         "Event loop is closed")

FIRST_RUN = textwrap.dedent("""
    import logging, sys
    sys.modules["torch"] = None  # the demo's install has no PyTorch (transformers remarks on that when imported)
    logging.basicConfig(level=logging.INFO)  # the log level `serve` and `train` set
    from motionvla_jax import cli

    out = sys.argv[1]
    for command in (["data", "fixture", "jaco_play", "--data-dir", out + "/rlds"],
                    ["data", "stats", "jaco_play", "--data-dir", out + "/rlds"],  # rotations unused: no warning
                    ["convert", "tiny-hf", out + "/hf"],  # jax starts (backend probing) and writes the checkpoint
                    ["convert", "import-hf", out + "/hf", "--out", out + "/ck"]):  # orbax writes
        assert cli.main(command) == 0, command
    import transformers  # what the tokenizer of a command imports, after the CLI's entry
    from motionvla_jax.train.checkpoint import manager
    manager(out + "/ck", read_only=True).close()  # what serve's checkpoint load opens
    logging.getLogger("absl").warning("a real warning of orbax")  # still shown

    from motionvla_jax.data import pipeline
    pipe = pipeline.build_pipeline(pipeline.PipelineConfig(
        datasets=("jaco_play",), data_dir=out + "/rlds", stage="finetune", batch_size=2, seq_len=96, augment=False))
    it = iter(pipe)
    next(it)  # left unclosed: collected while the interpreter exits
    assert cli.main(["data", "fixture", "bridge_orig", "--data-dir", out + "/tf", "--format", "tfrecord"]) == 0
    from motionvla_jax.data.sources import open_dataset
    tfrecords = open_dataset("bridge_orig", out + "/tf", "train")
    tfrecords[0]  # its open shard files are closed when it is collected at exit
    print("first run done")
""")


def test_first_run_says_nothing_a_user_cannot_act_on(tmp_path):
    env = dict(os.environ, JAX_PLATFORMS="")  # jax probes its backends as on a user's machine
    env.pop("TRANSFORMERS_NO_ADVISORY_WARNINGS", None)
    done = subprocess.run([sys.executable, "-c", FIRST_RUN, str(tmp_path)], capture_output=True, text=True,
                          env=env, cwd=tmp_path, timeout=600)
    assert done.returncode == 0 and "first run done" in done.stdout, done.stderr[-3000:]
    noise = [line for line in done.stderr.splitlines() if any(n in line for n in NOISE)]
    assert not noise, noise
    assert "a real warning of orbax" in done.stderr


def test_the_console_script_reports_a_mistyped_flag_in_one_line(tmp_path):
    script = Path(sys.executable).parent / "motionvla"
    done = subprocess.run([str(script), "demo", "--out", str(tmp_path), "--stpes", "4"], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 2
    assert done.stderr == ("motionvla demo: error: unknown flag --stpes; did you mean --steps? "
                           "(motionvla demo --help lists the flags)\n")


def test_a_mistyped_train_override_names_the_flag_it_meant(tmp_path, capsys):
    code = cli.main(["train", "tiny-finetune-libero_spatial", "--stpes", "4", "--workdir", str(tmp_path / "w")])
    err = capsys.readouterr().err
    assert code == 2 and len(err.splitlines()) == 1
    assert "unknown flag --stpes; did you mean --steps?" in err
    assert cli.main(["train", "tiny-finetune-libero_spatial", "--optim.lrr", "1", "--print-config"]) == 2
    assert "unknown flag --optim.lrr; did you mean --optim.lr?" in capsys.readouterr().err
    assert not (tmp_path / "w").exists()


@pytest.mark.parametrize("argv, line", [
    (["sim", "generate", "metaworld", "--out", "x", "--epsiodes", "1"], "unknown flag --epsiodes; did you mean --episodes?"),
    (["data", "stats", "jaco_play", "--data-dirr", "D"], "unknown flag --data-dirr; did you mean --data-dir? "
                                                         "The following arguments are required: --data-dir"),
    (["data", "stats", "jaco_play", "--data-dir"], "argument --data-dir: expected one argument")])
def test_every_argparse_command_says_the_same(argv, line, capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.main(argv)
    err = capsys.readouterr().err
    prog = "motionvla " + " ".join(w for w in argv[:3] if w != "jaco_play")
    assert exit_.value.code == 2 and err == f"{prog}: error: {line} ({prog} --help lists the flags)\n"


def test_unknown_flag_line():
    known = dotted_flags({"steps": 1, "optim": {"lr": 1e-3, "weight_decay": 0.0}}) + ["--out"]
    assert known == ["--steps", "--optim", "--optim.lr", "--optim.weight-decay", "--out"]
    assert unknown_flag_line(["--stpes", "4"], known) == "unknown flag --stpes; did you mean --steps?"
    assert unknown_flag_line(["--optim.weight_decay=1"], known) == (
        "unknown flag --optim.weight_decay; did you mean --optim.weight-decay?")
    assert unknown_flag_line(["--zzz", "--zzz", "--ot"], known) == "unknown flag --zzz; unknown flag --ot; did you " \
                                                                   "mean --out?"
    assert unknown_flag_line(["4"], known) == "unexpected argument 4"


@pytest.mark.parametrize("group", [["demo"], ["experiment", "metaworld"], ["sim", "generate", "metaworld"]])
def test_out_must_be_a_directory(group, tmp_path, capsys):
    file = tmp_path / "results.json"
    file.write_text("{}")
    for out in (file, file / "sub"):
        assert cli.main([*group, "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert "--out must be a directory" in err and f"{file} is a file" in err and len(err.splitlines()) == 1
    assert file.read_text() == "{}"


def _entry(q01, q99, lo, hi):
    return {"action": {"q01": q01, "q99": q99, "min": lo, "max": hi, "mask": [True] * 6 + [False]}}


def test_constant_dimensions_are_one_line_unless_declared_unused():
    zero = [0.0] * 7
    entry = _entry(zero, [1, 1, 1, 0, 0, 0, 1], zero, [1, 1, 1, 0, 0, 0, 1])
    lines = stats.narrow_dimensions(entry)
    assert len(lines) == 1 and lines[0].startswith("action dimensions 3 (droll), 4 (dpitch), 5 (dyaw) have q01 ~= q99")
    assert stats.narrow_dimensions(entry, unused=(3, 4, 5)) == []
    assert stats.narrow_dimensions(entry, unused=(3, 4)) == [stats.narrow_dimensions(
        _entry(zero, [1, 1, 1, 1, 1, 0, 1], zero, [1] * 7))[0]]  # the one left is named alone
    # a dimension declared unused that varies after all: the declaration is wrong, and said so
    varying = _entry(zero, [1, 1, 1, 0, 0, 0, 1], zero, [1, 1, 1, 0, 0, 0.5, 1])
    (line,) = stats.narrow_dimensions(varying, unused=(3, 4, 5))
    assert "5 (dyaw) (0 .. 0.5) is declared unused but varies" in line
    # printed once per statistics file and process, however many runs read it
    out = io.StringIO()
    for _ in range(4):
        stats.warn_narrow_dimensions("x", entry, out, key="/data/x/dataset_statistics_1.json")
    assert out.getvalue().count("warning:") == 1


def test_metaworld_and_xyz_only_datasets_warn_nothing(tmp_path):
    assert registry.get("metaworld_v3").unused_action_dims == registry.get("jaco_play").unused_action_dims == (3, 4, 5)
    fixtures.write_fixture("metaworld_v3", tmp_path, num_episodes=2, seed=0)
    out = io.StringIO()
    entry = stats.dataset_statistics("metaworld_v3", tmp_path, stream=out, use_cache=False)
    assert "warning" not in out.getvalue()
    # the statistics stay OpenVLA's: the unused rotation is constant, so it normalizes to 0 and back to 0 exactly
    assert entry["action"]["mask"] == [True] * 6 + [False]
    assert entry["action"]["min"][3:6] == entry["action"]["max"][3:6] == [0.0, 0.0, 0.0]


def test_declarations_name_their_unused_dimensions():
    base = {"name": "arm", "fps": 10, "image_key": "image", "action": {"key": "a"}}
    assert declared.parse(base, "arm.json").unused_action_dims == ()
    assert declared.parse({**base, "unused_action_dims": ["dz"]}, "arm.json").unused_action_dims == (2,)
    no_rotation = {**base, "action": {"key": "a", "rotation": "none", "gripper_at": 3}}
    assert declared.parse(no_rotation, "arm.json").unused_action_dims == (3, 4, 5)
    with pytest.raises(declared.DeclarationError, match=r"arm.json: unused_action_dims: .* got \['gripper'\]"):
        declared.parse({**base, "unused_action_dims": ["gripper"]}, "arm.json")


def test_skips_no_log_has_said_are_logged_at_exit_and_only_then(caplog):
    counter = skips.SkipCounter(["first_use_a"])
    counter.add("first_use_a", "non_finite", 2)
    restored = skips.SkipCounter(["first_use_b"])
    restored.load_state({"first_use_b/empty_episode": 5})  # logged by the run that counted them
    with caplog.at_level("INFO", logger="motionvla_jax.data.skips"):
        skips._log_unlogged_counts()  # what atexit runs, before the interpreter's teardown
        skips._log_unlogged_counts()
    said = [r.getMessage() for r in caplog.records if "first_use_" in r.getMessage()]
    assert said == ["data pipeline: skipped 2 records/episodes (first_use_a: non_finite=2)"]


def test_a_failed_restore_leaves_no_closed_loop_callbacks(tmp_path):
    """orbax closes its event loop while the other reads of a damaged step are still in flight; each of them
    raised `Event loop is closed` at random, after the one line of the fallback (8 tries make it near certain)."""
    import jax
    import orbax.checkpoint as ocp

    from motionvla_jax.train.checkpoint import CheckpointError, newest_usable

    tree = {f"w{i}": np.arange(2000.0) + i for i in range(100)}
    with ocp.CheckpointManager(tmp_path, options=ocp.CheckpointManagerOptions()) as mgr:
        mgr.save(1, args=ocp.args.Composite(params=ocp.args.StandardSave(tree)))
    for blob in (tmp_path / "1" / "params" / "d").rglob("*"):
        blob.write_bytes(b"\0" * 16)
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    target = {k: jax.ShapeDtypeStruct(v.shape, v.dtype, sharding=device) for k, v in tree.items()}
    seen, previous = [], sys.unraisablehook
    sys.unraisablehook = seen.append
    try:
        with ocp.CheckpointManager(tmp_path, options=ocp.CheckpointManagerOptions(read_only=True)) as mgr:
            for _ in range(8):
                with pytest.raises(CheckpointError, match="checkpoint cannot be restored"):
                    newest_usable(mgr, 1, lambda step: mgr.restore(step, args=ocp.args.Composite(
                        params=ocp.args.StandardRestore(target))))
        time.sleep(0.5)
        gc.collect()
        sys.unraisablehook(type("U", (), {"exc_value": ValueError("other"), "exc_traceback": None,
                                          "object": None})())  # any other unraisable still reaches the hook
    finally:
        sys.unraisablehook = previous
    assert [str(u.exc_value) for u in seen] == ["other"]
