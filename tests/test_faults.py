"""Faults, bad input and first use (docs/faults.md), one test per category on the real readers and commands.

Each CLI case asserts exit status 2, exactly one stderr line that names the file (and field) and no traceback;
pipeline cases assert a counted skip. Fixtures are written by the tests.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from motionvla_jax import atomic, cli
from motionvla_jax.data import errors, fixtures, index, pipeline, sources, stats
from motionvla_jax.data.steps import IntegerFeatureWarning, StepTable

ROOT = Path(__file__).resolve().parents[1]
NAME = "jaco_play"
SAMPLE = ROOT / "motionvla_jax" / "assets" / "metaworld_sample.npz"


def run_cli(capsys, *argv) -> tuple[int, str, str]:
    code = cli.main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def one_line_error(capsys, *argv, names: tuple[str, ...]) -> str:
    """Runs the command; asserts status 2 and one error line holding every string of ``names``."""
    code, _, err = run_cli(capsys, *argv)
    lines = [line for line in err.splitlines() if ": error: " in line]
    assert code == 2, err
    assert "Traceback" not in err, err
    assert len(lines) == 1, err
    for name in names:
        assert str(name) in lines[0], (name, lines[0])
    return lines[0]


@pytest.fixture(scope="module")
def tfrecord_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("faults_tf")
    fixtures.write_fixture(NAME, root, num_episodes=3, seed=3, file_format="tfrecord", num_steps=(6, 7))
    return root


def _copy(src_root: Path, dst_root: Path) -> Path:
    shutil.copytree(src_root / NAME, dst_root / NAME)
    for cache in (dst_root / NAME).glob("*/dataset_statistics_*.json"):
        cache.unlink()
    return dst_root / NAME / "0.1.0"


def _flip_payload_bit(dataset: Path) -> Path:
    """Flips one bit inside the first record of the first train shard; returns the shard."""
    shard = sorted(dataset.glob(f"{NAME}-train.tfrecord-00000-*"))[0]
    data = bytearray(shard.read_bytes())
    data[12 + 200] ^= 0x10
    shard.write_bytes(bytes(data))
    return shard


# --- silently wrong ------------------------------------------------------------------------------------------

def test_a_flipped_bit_is_an_error_naming_file_record_and_dataset_or_a_counted_skip(tfrecord_dir, tmp_path, capsys):
    dataset = _copy(tfrecord_dir, tmp_path)
    shard = _flip_payload_bit(dataset)
    one_line_error(capsys, "data", "stats", NAME, "--data-dir", tmp_path, "--no-cache",
                   names=(str(shard), "record 0", f"dataset '{NAME}'", "crc32c"))
    counter = pipeline.skips.SkipCounter((NAME,))
    source = sources.StandardSource(NAME, tmp_path, "train")
    built = index.build_index(NAME, len(source), source.__getitem__, skips=counter)
    assert counter.get(NAME, "corrupt_record") == 1 and built.num_episodes == 2


def test_huge_magnitudes_are_refused_like_non_finite_values(tmp_path, capsys):
    with np.load(SAMPLE) as data:
        fields = {k: data[k] for k in data.files}
    actions = fields["actions"].astype(np.float64)
    ends = fields["episode_ends"]
    actions[ends[0] + 4, 2] = 1e308  # episode 1, step 4, dimension 2
    np.savez(tmp_path / "huge.npz", **{**fields, "actions": actions})
    one_line_error(capsys, "motion", "label", tmp_path / "huge.npz", "--out", tmp_path / "l.jsonl",
                   names=("huge.npz", "episode 1", "step 4", "dimension 2", "too large"))
    # In a record: 3e38 is a finite float32 that overflows every sum; the error names episode, step and field.
    raw = {"steps": [{"action": {"world_vector": np.array([0, 3e38, 0], np.float32)}} for _ in range(3)]}
    with pytest.raises(errors.NonFiniteError, match=r"episode 7, step 0, field 'action/world_vector'.*too large"):
        StepTable(raw, dataset=NAME, episode=7).array("action/world_vector", (3,))
    assert pipeline.skips.reason_of(errors.NonFiniteError("x", dataset=NAME)) == "non_finite"  # a counted skip


def test_integer_features_warn_once_or_are_refused_where_the_schema_says_float():
    raw = {"steps": [{"action": {"world_vector": np.array([1, 0, 0], np.int64)},
                      "observation": {"counter": np.array([t], np.int32)}} for t in range(3)]}
    table = StepTable(raw, dataset=NAME, episode=0)
    with pytest.raises(errors.ShapeError, match=r"field 'action/world_vector'.*int64.*declares float32"):
        table.array("action/world_vector", (3,))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("default")
        for _ in range(3):
            values = table.array("observation/counter", (1,))
    assert values.dtype == np.float32
    assert len([w for w in caught if issubclass(w.category, IntegerFeatureWarning)]) == 1


def test_plot_out_dir_and_bytes_instructions(tmp_path, capsys):
    with np.load(SAMPLE) as data:
        fields = {k: data[k] for k in data.files}
    fields["instructions"] = np.array([s.encode() for s in fields["instructions"]], dtype=object).astype(bytes)
    np.savez(tmp_path / "bytes.npz", **fields)
    out_dir = tmp_path / "plots"
    out_dir.mkdir()
    code, _, err = run_cli(capsys, "motion", "plot", tmp_path / "bytes.npz", "--episode", 1, "--out", out_dir)
    assert code == 0 and f"wrote {out_dir / 'episode_001.png'}" in err and (out_dir / "episode_001.png").is_file()
    code, _, err = run_cli(capsys, "motion", "plot", tmp_path / "bytes.npz", "--out", tmp_path / "noext")
    assert code == 0 and (tmp_path / "noext.png").is_file() and f"wrote {tmp_path / 'noext.png'}" in err
    assert "no --stats" in err  # the safe default says what it did
    from motionvla_jax.motion.episodes import load_episode_file

    assert not any(s.startswith("b'") for s in load_episode_file(tmp_path / "bytes.npz").instructions)
    from motionvla_jax.motion import plot

    # A label's look is a function of the label alone (the same in every episode); words map to distinct looks.
    looks = {text: plot.label_style(text) for text in ("move up", "move down", "move up, tilt up",
                                                         "move up, rotate clockwise", "close gripper", "stop")}
    assert len(set(looks.values())) == len(looks) and plot.label_style("move up") == looks["move up"]
    assert plot._plural(1, "segment") == "1 segment" and plot._plural(3, "segment") == "3 segments"
    assert "look ahead" in plot.LOOK_AHEAD_NOTE


# --- one clear line instead of a traceback -------------------------------------------------------------------

def test_output_problems_are_one_line_naming_the_path(tmp_path, capsys):
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    one_line_error(capsys, "motion", "label", SAMPLE, "--out", a_file / "labels.jsonl", names=(str(a_file),))
    (tmp_path / "a_dir").mkdir()
    one_line_error(capsys, "motion", "label", SAMPLE, "--out", tmp_path / "a_dir",
                   names=(str(tmp_path / "a_dir"), "directory"))


def test_damaged_inputs_are_one_line_naming_the_file(tmp_path, capsys):
    good = SAMPLE.read_bytes()
    (tmp_path / "truncated.npz").write_bytes(good[: len(good) // 2])
    one_line_error(capsys, "motion", "label", tmp_path / "truncated.npz", "--out", tmp_path / "x.jsonl",
                   names=("truncated.npz", "not a readable .npz"))
    np.savez(tmp_path / "objects.npz", actions=np.array([[None] * 7], dtype=object))
    one_line_error(capsys, "motion", "label", tmp_path / "objects.npz", "--out", tmp_path / "x.jsonl",
                   names=("objects.npz",))
    (tmp_path / "stats.json").write_text(json.dumps({"q01": ["a"] * 7, "q99": [1] * 7}))
    one_line_error(capsys, "motion", "label", SAMPLE, "--stats", tmp_path / "stats.json", "--out",
                   tmp_path / "x.jsonl", names=("stats.json", "'q01'"))
    (tmp_path / "bad.json").write_text("{not json")
    one_line_error(capsys, "motion", "label", SAMPLE, "--stats", tmp_path / "bad.json", "--out",
                   tmp_path / "x.jsonl", names=("bad.json", "JSON"))
    with pytest.raises(ValueError, match=r"bad.json: not valid JSON"):
        stats.load_dataset_statistics(tmp_path / "bad.json")
    (tmp_path / "nonnum.json").write_text(json.dumps({NAME: {"action": {k: ["x"] * 7 for k in
                                                                        ("q01", "q99", "min", "max", "mask")}}}))
    with pytest.raises(ValueError, match=rf"nonnum.json: dataset '{NAME}' field 'action.q01'"):
        stats.load_dataset_statistics(tmp_path / "nonnum.json")


def test_damaged_dataset_files_name_the_file(tfrecord_dir, tmp_path, capsys):
    dataset = _copy(tfrecord_dir, tmp_path / "meta")
    (dataset / "dataset_info.json").write_text('{"name": ')
    one_line_error(capsys, "data", "stats", NAME, "--data-dir", tmp_path / "meta", "--no-cache",
                   names=(str(dataset / "dataset_info.json"), "not valid JSON"))
    fixtures.write_fixture(NAME, tmp_path / "ar", num_episodes=2, seed=1, num_steps=(5, 6))
    shard = sorted((tmp_path / "ar" / NAME / "0.1.0").glob(f"{NAME}-train.array_record-*"))[0]
    shard.write_bytes(shard.read_bytes()[:5000])
    one_line_error(capsys, "data", "stats", NAME, "--data-dir", tmp_path / "ar", "--no-cache",
                   names=(str(shard), f"dataset '{NAME}'", "episode 0", "cannot read record"))


def test_damaged_safetensors_and_indexes_name_the_file(tmp_path):
    from safetensors.numpy import save_file

    from motionvla_jax.convert.safetensors_io import CheckpointFormatError, SafetensorsReader

    save_file({"w": np.ones((4, 4), np.float32)}, str(tmp_path / "model.safetensors"))
    body = (tmp_path / "model.safetensors").read_bytes()
    for label, data in (("bad header", body[:8] + b"{nope" + body[13:]),
                        ("huge header", (10**15).to_bytes(8, "little") + body[8:]), ("truncated", body[:-8])):
        (tmp_path / "model.safetensors").write_bytes(data)
        with pytest.raises(CheckpointFormatError, match=r"model.safetensors: not a readable safetensors file"):
            SafetensorsReader(tmp_path).get("w")
    index = tmp_path / "model.safetensors.index.json"
    index.write_text(json.dumps({"weight_map": ["w"]}))
    with pytest.raises(CheckpointFormatError, match=r"index.json: 'weight_map' must be an object"):
        SafetensorsReader(tmp_path)


def test_damaged_caches_are_rebuilt(tfrecord_dir, tmp_path, capsys):
    dataset = _copy(tfrecord_dir, tmp_path)
    assert run_cli(capsys, "data", "stats", NAME, "--data-dir", tmp_path)[0] == 0
    cache = next(dataset.glob("dataset_statistics_*.json"))
    expected = json.loads(cache.read_text())
    cache.write_text('{"action": ')  # what a kill mid-write used to leave
    code, out, err = run_cli(capsys, "data", "stats", NAME, "--data-dir", tmp_path)
    assert code == 0 and "damaged cache" in err and json.loads(out)[NAME] == expected
    from motionvla_jax.data import index_cache

    damaged = tmp_path / "index.npz"
    damaged.write_bytes(b"PK\x03\x04 truncated")
    assert index_cache.load(damaged) is None


# --- writes that a kill can break ----------------------------------------------------------------------------

KILL_WRITER = """
import json, sys, time
from motionvla_jax import atomic
target = sys.argv[1]
atomic.write_text(target, json.dumps({"version": 1, "pad": "x" * 100000}))
with atomic.atomic_path(target) as tmp, open(tmp, "w") as f:  # the next version, killed half way
    f.write(json.dumps({"version": 2, "pad": "y" * 100000})[:50000])
    f.flush()
    print("half written", flush=True)
    time.sleep(60)
"""


def test_kill_9_during_an_atomic_write_leaves_the_old_whole_file(tmp_path):
    target = tmp_path / "dataset_info.json"
    proc = subprocess.Popen([sys.executable, "-c", KILL_WRITER, str(target)], cwd=ROOT, stdout=subprocess.PIPE,
                            text=True)
    try:
        assert proc.stdout.readline().strip() == "half written"
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert json.loads(target.read_text())["version"] == 1  # the reader sees the old file, whole
    leftovers = [p.name for p in tmp_path.iterdir() if p != target]
    assert len(leftovers) == 1 and ".tmp" in leftovers[0]  # the half file is a temp name no reader opens
    # The next writer replaces the target whole; a directory build that is killed never gets the final name.
    atomic.write_text(target, "{}")
    assert target.read_text() == "{}"


KILLED_CONVERT = """
import sys, time
from motionvla_jax.data import convert_format
make_progress = convert_format.make_progress
def paused_progress(*args, **kwargs):  # the real converter, paused after its first record so the parent can kill it
    bar = make_progress(*args, **kwargs)
    update = bar.update
    def slow_update(n=1):
        update(n)
        print("converting", flush=True)
        time.sleep(60)
    bar.update = slow_update
    return bar
convert_format.make_progress = paused_progress
convert_format.convert_tfrecord_to_array_record(sys.argv[1], sys.argv[2])
"""


def test_kill_9_during_data_convert_leaves_no_finished_looking_dir(tfrecord_dir, tmp_path, capsys):
    out = tmp_path / "ar"
    dst = out / NAME / "0.1.0"
    proc = subprocess.Popen([sys.executable, "-c", KILLED_CONVERT, str(tfrecord_dir / NAME / "0.1.0"), str(dst)],
                            cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "converting"
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert not dst.exists() and len(list(dst.parent.glob(f"0.1.0{atomic.PARTIAL_TAG}*"))) == 1
    code, _, err = run_cli(capsys, "data", "convert", NAME, "--data-dir", tfrecord_dir, "--out-dir", out)
    assert code == 0 and "left by an interrupted run" in err
    assert len(sources.EpisodeSource(dst, "train")) == 3 and not list(dst.parent.glob("*partial*"))


def test_half_written_output_dirs_are_recognised_and_replaced(tfrecord_dir, tmp_path, capsys):
    out = tmp_path / "ar"
    half = out / NAME / "0.1.0"
    half.mkdir(parents=True)
    (half / f"{NAME}-train.array_record-00000-of-00002").write_bytes(b"half")  # no dataset_info.json
    stale = out / NAME / f"0.1.0{atomic.PARTIAL_TAG}999999-deadbeef"
    stale.mkdir()
    code, out_text, err = run_cli(capsys, "data", "convert", NAME, "--data-dir", tfrecord_dir, "--out-dir", out)
    assert code == 0 and "half-written" in err and not stale.exists()
    assert len(sources.EpisodeSource(half, "train")) == 3
    one_line_error(capsys, "data", "convert", NAME, "--data-dir", tfrecord_dir, "--out-dir", out,
                   names=(str(half), "already holds a prepared dataset"))
    info = json.loads((half / "dataset_info.json").read_text())
    assert "disableShuffling" not in info  # what dlimp/OpenVLA read must match real releases
    assert "disableShuffling" not in json.loads((tfrecord_dir / NAME / "0.1.0" / "dataset_info.json").read_text())


# --- paths that climb out ------------------------------------------------------------------------------------

def test_versions_and_shards_cannot_climb_out(tfrecord_dir, tmp_path, capsys):
    one_line_error(capsys, "data", "stats", NAME, "--data-dir", tfrecord_dir, "--version", "../../x",
                   names=("--version", "../../x", "MAJOR.MINOR.PATCH"))
    dataset = _copy(tfrecord_dir, tmp_path / "climb")
    info = json.loads((dataset / "dataset_info.json").read_text())
    for split in info["splits"]:
        split["filepathTemplate"] = "../../{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}"
    (dataset / "dataset_info.json").write_text(json.dumps(info))
    for command in ("stats", "convert"):
        extra = ["--out-dir", tmp_path / "out"] if command == "convert" else ["--no-cache"]
        one_line_error(capsys, "data", command, NAME, "--data-dir", tmp_path / "climb", *extra,
                       names=("dataset_info.json", "lies outside the dataset directory"))
    from safetensors.numpy import save_file

    from motionvla_jax.convert.safetensors_io import CheckpointFormatError, SafetensorsReader

    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    save_file({"w": np.ones(2, np.float32)}, str(tmp_path / "outside.safetensors"))
    (ckpt / "model.safetensors.index.json").write_text(json.dumps({"weight_map": {"w": "../outside.safetensors"}}))
    with pytest.raises(CheckpointFormatError, match=r"'../outside.safetensors' lies outside the checkpoint"):
        SafetensorsReader(ckpt)


# --- determinism and resume across settings ------------------------------------------------------------------

def _batches(it, n):
    return [next(it) for _ in range(n)]


def test_batches_do_not_depend_on_the_worker_count_and_states_convert(tfrecord_dir):
    config = pipeline.PipelineConfig(datasets=(NAME,), data_dir=str(tfrecord_dir), stage="finetune", batch_size=3,
                                     seq_len=96, augment=True, log_every_s=3600.0)
    serial = iter(pipeline.build_pipeline(config, process_index=0, process_count=1))
    expected = _batches(serial, 4)
    state0 = None
    two = iter(pipeline.build_pipeline(pipeline.dataclasses.replace(config, num_workers=2),
                                       process_index=0, process_count=1))
    try:
        got = _batches(two, 2)
        state2 = two.get_state()
        assert state2["num_workers"] == 2 and state2["position"] == 6
        got += _batches(two, 2)
    finally:
        two.close()
    for a, b in zip(expected, got):
        np.testing.assert_array_equal(a.tokens, b.tokens)
        np.testing.assert_array_equal(a.images, b.images)
    # A 2-worker state restored into a 0-worker pipeline continues where it stopped (and back).
    resumed = iter(pipeline.build_pipeline(config, process_index=0, process_count=1))
    resumed.set_state(state2)
    for a, b in zip(expected[2:], _batches(resumed, 2)):
        np.testing.assert_array_equal(a.tokens, b.tokens)
    state0 = resumed.get_state()
    assert pipeline.state_at(state0["position"], 2)["iterators_in_use_states"] == [{"next_index": 6}] * 2
    with pytest.raises(pipeline.IteratorStateError, match="not a data pipeline iterator state"):
        resumed.set_state({"next_index": 3})
    other_seed = iter(pipeline.build_pipeline(pipeline.dataclasses.replace(config, seed=5), process_index=0,
                                              process_count=1))
    with pytest.raises(pipeline.IteratorStateError, match=r"another record order \(seed: saved 0, now 5\)"):
        other_seed.set_state(state0)


UNGUARDED = """
from motionvla_jax.data import pipeline
config = pipeline.PipelineConfig(datasets=("jaco_play",), data_dir={data_dir!r}, stage="finetune", batch_size=2,
                                 seq_len=96, num_workers=1, log_every_s=3600.0)
next(iter(pipeline.build_pipeline(config, process_index=0, process_count=1)))
"""


def test_workers_started_without_a_main_guard_are_refused(tfrecord_dir, tmp_path):
    script = tmp_path / "train_script.py"
    script.write_text(UNGUARDED.format(data_dir=str(tfrecord_dir)))
    result = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=240, cwd=ROOT)
    assert result.returncode != 0
    assert "MainGuardError" in result.stderr and "__main__" in result.stderr and "line 5" in result.stderr
    assert "Worker process" not in result.stderr  # refused before any worker was started


def test_the_launcher_stops_the_others_when_one_fails():
    start = time.monotonic()
    result = subprocess.run(["bash", str(ROOT / "launch" / "local_multihost.sh"), "3", "--", "bash", "-c",
                             'if [ "$MOTIONVLA_PROCESS_ID" = 1 ]; then exit 3; fi; sleep 60'],
                            capture_output=True, text=True, timeout=50)
    assert result.returncode == 3 and time.monotonic() - start < 20
    assert "stopping the others" in result.stderr


def test_a_missing_peer_fails_within_the_configured_timeout():
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "MOTIONVLA_COORDINATOR": "127.0.0.1:0",
           "MOTIONVLA_NUM_PROCESSES": "2", "MOTIONVLA_PROCESS_ID": "0", "MOTIONVLA_INIT_TIMEOUT_S": "2"}
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        env["MOTIONVLA_COORDINATOR"] = f"127.0.0.1:{s.getsockname()[1]}"
    start = time.monotonic()
    result = subprocess.run([sys.executable, "-c", "from motionvla_jax.parallel import distributed; "
                             "distributed.initialize()"], env=env, capture_output=True, text=True, timeout=120)
    assert result.returncode != 0 and time.monotonic() - start < 60
    assert "waiting at most 2 s" in result.stderr


# --- first use -----------------------------------------------------------------------------------------------

def test_first_use_messages_and_help(tfrecord_dir, tmp_path, capsys):
    from motionvla_jax.convert import UnknownCheckpointKindError, detect_kind

    with pytest.raises(UnknownCheckpointKindError, match="only DINOv2 with registers"):
        detect_kind({"model_type": "dinov2", "architectures": ["Dinov2Model"]})
    one_line_error(capsys, "data", "inspect", NAME, "--data-dir", tfrecord_dir, "--seq-len", "10", "--out-dir",
                   tmp_path / "i", names=("the prompt needs", "tokens, seq_len is 10", "--seq-len"))
    code, out, err = run_cli(capsys, "data", "fixture", "viola", "--data-dir", tmp_path / "fx", "--episodes", 1)
    assert code == 0 and "Downloading" not in out + err and "%|" not in out + err
    for argv, options in ((["motion", "plot"], ["--episode"]), (["motion", "label"], ["--method"]),
                          (["data", "inspect"], ["--stage", "--split", "--seq-len"]),
                          (["convert", "verify"], ["hf_dir"]),
                          (["data", "fixture"], ["--format", "--seed"]), (["data", "stats"], ["--out"])):
        for option in options:
            assert _help_of(argv, option), (argv, option)
    assert "stdout" in _help_of(["data", "stats"], "--out")


def _help_of(argv: list[str], option: str) -> str:
    """The help text of ``option`` of command ``argv`` (e.g. ["motion", "plot"]), from the real parser."""
    import argparse

    parser = cli.build_parser(argv[0])
    for word in argv:
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parser = sub.choices[word]
    action = next(a for a in parser._actions if option in a.option_strings or a.dest == option)
    return action.help or ""
