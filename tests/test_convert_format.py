"""TFRecord -> array_record conversion: identical records and values, tfds layout, CLI with progress."""

import io
import json

import pytest

from motionvla_jax.cli import main
from motionvla_jax.data import fixtures, sources
from motionvla_jax.data.convert_format import convert_tfrecord_to_array_record


@pytest.fixture(scope="module")
def tfrecord_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("tfrecord")
    fixtures.write_fixture("taco_play", root, num_episodes=5, seed=4, file_format="tfrecord", num_shards=3,
                           num_steps=(5, 7))
    return root


def test_round_trip_keeps_every_record(tfrecord_dir, tmp_path):
    src = tfrecord_dir / "taco_play" / "0.1.0"
    out = io.StringIO()
    lengths = convert_tfrecord_to_array_record(src, tmp_path / "taco_play" / "0.1.0", stream=out)
    assert lengths == {"train": [2, 1, 2], "test": [1]}
    assert "convert taco_play: 100%" in out.getvalue() and "6/6" in out.getvalue()
    dst = tmp_path / "taco_play" / "0.1.0"
    assert sorted(p.name for p in dst.glob("*array_record*")) == [
        "taco_play-test.array_record-00000-of-00001", "taco_play-train.array_record-00000-of-00003",
        "taco_play-train.array_record-00001-of-00003", "taco_play-train.array_record-00002-of-00003"]
    info = json.loads((dst / "dataset_info.json").read_text())
    assert info["fileFormat"] == "array_record"
    assert (dst / "features.json").read_text() == (src / "features.json").read_text()

    from array_record.python.array_record_module import ArrayRecordReader

    tf_source = sources.EpisodeSource(src, "all")
    raw_out = []
    for path in sorted(dst.glob("taco_play-test.*")) + sorted(dst.glob("taco_play-train.*")):
        reader = ArrayRecordReader(str(path))
        raw_out.extend(reader.read(list(range(reader.num_records()))))
    # "all" lists splits in dataset_info order; compare as sets of serialized records
    assert sorted(raw_out) == sorted(tf_source.raw_record(i) for i in range(len(tf_source)))

    standard_tf = sources.open_dataset("taco_play", tfrecord_dir, "all")
    standard_ar = sources.open_dataset("taco_play", tmp_path, "all")
    for i in range(len(standard_tf)):
        a, b = standard_tf[i], standard_ar[i]
        assert a.instruction == b.instruction and a.images == b.images
        assert (a.actions == b.actions).all() and (a.states == b.states).all()


def test_convert_refuses_to_overwrite_and_non_tfrecord(tfrecord_dir, tmp_path):
    src = tfrecord_dir / "taco_play" / "0.1.0"
    convert_tfrecord_to_array_record(src, tmp_path / "a", stream=io.StringIO())
    with pytest.raises(ValueError, match="already holds a prepared dataset"):
        convert_tfrecord_to_array_record(src, tmp_path / "a", stream=io.StringIO())
    with pytest.raises(ValueError, match="convert reads tfrecord datasets"):
        convert_tfrecord_to_array_record(tmp_path / "a", tmp_path / "b", stream=io.StringIO())


def test_cli_convert(tfrecord_dir, tmp_path, capsys):
    assert main(["data", "convert", "taco_play", "--data-dir", str(tfrecord_dir), "--out-dir", str(tmp_path)]) == 0
    captured = capsys.readouterr()
    assert "wrote 6 episodes (train: 5, test: 1)" in captured.out
    assert "convert taco_play: 100%" in captured.err and "6/6" in captured.err  # the progress bar ran to the end
    assert len(sources.open_dataset("taco_play", tmp_path, "train")) == 5
    assert main(["data", "convert", "taco_play", "--data-dir", str(tmp_path / "missing"),
                 "--out-dir", str(tmp_path)]) == 2


def test_cli_fixture_writes_a_readable_dataset(tmp_path, capsys):
    assert main(["data", "fixture", "libero_10_no_noops", "--data-dir", str(tmp_path), "--episodes", "2",
                 "--format", "tfrecord"]) == 0
    assert "wrote tfrecord fixture (train: 2)" in capsys.readouterr().out
    source = sources.open_dataset("libero_10_no_noops", tmp_path)
    assert source.raw.file_format == "tfrecord" and len(source) == 2
    import pickle

    clone = pickle.loads(pickle.dumps(source.raw))
    assert clone._parts[0].index == source.raw._parts[0].index
    assert main(["data", "fixture", "libero_10_no_noops", "--data-dir", str(tmp_path)]) == 2  # exists already
