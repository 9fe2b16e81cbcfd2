"""Every registered dataset's fixture is read (array_record and TFRecord) and standardized back to its latent truth;
bad content raises a DataError subclass naming dataset, episode, step and field."""

import copy
import io
import pickle
import struct

import numpy as np
import pytest
from PIL import Image

from motionvla_jax.data import errors, fixtures, registry, sources
from motionvla_jax.data.episode import StandardEpisode

STEPS = (6, 8)


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    root = tmp_path_factory.mktemp("rlds")
    out = {}
    for seed, name in enumerate(registry.names()):
        steps = 5 if name == "berkeley_autolab_ur5" else STEPS  # 480x640 float depth per step: keep it short
        out[name] = fixtures.write_fixture(name, root / "ar", num_episodes=2, seed=seed, num_steps=steps)
    for name in ("jaco_play", "bridge_orig", "libero_goal_no_noops", "viola"):
        out[name, "tfrecord"] = fixtures.write_fixture(name, root / "tf", num_episodes=3, seed=7,
                                                       file_format="tfrecord", num_steps=STEPS)
    return root, out


def expected_rows(name, latent):
    """The raw steps the standardization keeps (Bridge drops its first and last)."""
    t = len(latent.open)
    keep = slice(1, t - 1) if name == "bridge_orig" else slice(0, t)
    return keep


@pytest.mark.parametrize("name", registry.names())
def test_fixture_standardizes_to_its_latent_truth(written, name):
    root, out = written
    fixture = out[name]
    assert fixture.path == root / "ar" / name / registry.get(name).versions[0]
    source = sources.open_dataset(name, root / "ar")
    assert len(source) == 2
    for i, latent in enumerate(fixture.truth["train"]):
        episode = source[i]
        keep = expected_rows(name, latent)
        assert isinstance(episode, StandardEpisode) and episode.dataset == name and episode.episode == i
        assert episode.instruction == latent.instruction
        assert episode.fps == registry.get(name).fps
        np.testing.assert_array_equal(episode.actions[:, 6], latent.open[keep])
        np.testing.assert_allclose(episode.actions[:, :3], latent.dpos[keep], atol=1e-5)
        if name in ("jaco_play", "metaworld_v3"):  # no rotation action
            np.testing.assert_array_equal(episode.actions[:, 3:6], 0.0)
        else:
            np.testing.assert_allclose(episode.actions[:, 3:6], latent.drot[keep], atol=1e-4)
        np.testing.assert_allclose(episode.states[:, :3], latent.pos[keep], atol=1e-5)
        if name == "metaworld_v3":  # the hand cannot rotate: orientation wobble is not kept
            np.testing.assert_array_equal(episode.states[:, 3:6], 0.0)
        else:
            np.testing.assert_allclose(episode.states[:, 3:6], latent.euler[keep], atol=1e-4)
        assert len(episode.images) == len(episode) and all(isinstance(b, bytes) for b in episode.images)
        decoded = episode.decode_images()
        h, w = fixture_shape(name)
        assert decoded.images.shape == (len(episode), h, w, 3) and decoded.images.dtype == np.uint8
        # the test pattern's green channel encodes the raw step index
        raw_steps = range(len(latent.open))[keep]
        np.testing.assert_allclose(decoded.images[:, h // 2, w // 2, 1], [(40 * t) % 256 for t in raw_steps], atol=6)


def fixture_shape(name):
    from motionvla_jax.data.schemas import RAW_SCHEMAS

    node = RAW_SCHEMAS[name]["steps"]
    for key in registry.get(name).image_key.split("/"):
        node = node[key]
    return node[1][:2]


def test_other_splits_are_written_and_readable(written):
    root, out = written
    assert set(out["jaco_play"].truth) == {"train", "test"}
    assert len(sources.EpisodeSource(out["jaco_play"].path, "test")) == 1
    assert len(sources.EpisodeSource(out["jaco_play"].path, "all")) == 3
    with pytest.raises(FileNotFoundError, match="no split 'val'"):
        sources.EpisodeSource(out["jaco_play"].path, "val")


@pytest.mark.parametrize("name", ["jaco_play", "bridge_orig", "libero_goal_no_noops", "viola"])
def test_tfrecord_reads_the_same_values_as_array_record(written, tmp_path, name):
    root, out = written
    tf_path = out[name, "tfrecord"].path
    shards = sorted(p.name for p in tf_path.glob("*.tfrecord-*"))
    assert f"{name}-train.tfrecord-00000-of-00002" in shards
    from motionvla_jax.data.convert_format import convert_tfrecord_to_array_record

    converted = tmp_path / name / tf_path.name
    convert_tfrecord_to_array_record(tf_path, converted, stream=io.StringIO())
    tf_source = sources.EpisodeSource(tf_path, "all", verify_crc=True)
    ar_source = sources.EpisodeSource(converted, "all")
    assert tf_source.file_format == "tfrecord" and ar_source.file_format == "array_record"
    assert len(tf_source) == len(ar_source) == sum(map(len, out[name, "tfrecord"].truth.values()))
    for i in range(len(tf_source)):
        assert_same_tree(tf_source[i], ar_source[i])


def assert_same_tree(a, b, path=""):
    if isinstance(a, dict):
        assert set(a) == set(b), path
        for key in a:
            assert_same_tree(a[key], b[key], f"{path}/{key}")
    elif hasattr(a, "__len__") and not isinstance(a, (bytes, str, np.ndarray)):
        assert len(a) == len(b), path
        for i in range(len(a)):
            assert_same_tree(a[i], b[i], f"{path}[{i}]")
    else:
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=path)


def test_sources_pickle_for_worker_processes(written):
    root, out = written
    for path in (out["viola"].path, out["viola", "tfrecord"].path):
        source = sources.EpisodeSource(path, "train")
        clone = pickle.loads(pickle.dumps(source))
        assert len(clone) == len(source)
        assert_same_tree(clone[1], source[1])


def test_missing_dataset_dir_names_the_expected_layout(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"jaco_play/\{0.1.0\}"):
        sources.dataset_dir("jaco_play", tmp_path)
    with pytest.raises(errors.UnknownDatasetError):
        sources.open_dataset("jaco", tmp_path)


def test_corrupt_tfrecord_is_detected(written, tmp_path):
    root, out = written
    import shutil

    copy_dir = tmp_path / "copy"
    shutil.copytree(out["jaco_play", "tfrecord"].path, copy_dir)
    shard = sorted(copy_dir.glob("*-train.tfrecord-00000-*"))[0]
    data = bytearray(shard.read_bytes())
    data[40] ^= 0xFF  # inside the first record's payload
    shard.write_bytes(bytes(data))
    with pytest.raises(errors.DataError, match="crc32c") as info:
        sources.EpisodeSource(copy_dir, "train", verify_crc=True)[0]
    assert info.value.episode == 0 and info.value.file == str(shard) and info.value.field == "record"
    # Without the check the parser must fail. One flipped byte can land in a string (the file_path holds the random
    # tmp dir, so offsets move between runs); a run of 0xff is an invalid protobuf varint wherever it starts.
    data[12:76] = b"\xff" * 64
    shard.write_bytes(bytes(data))
    with pytest.raises(errors.DataError, match="cannot read record"):
        sources.EpisodeSource(copy_dir, "train", verify_crc=False)[0]
    data[3] ^= 0xFF  # the length field: its crc catches it at index time
    shard.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="bad length crc"):
        sources.EpisodeSource(copy_dir, "train")


# --- bad content: each class raises a DataError subclass that says where --------------------------------------

@pytest.fixture(scope="module")
def raw_episode():
    rng = np.random.default_rng(0)
    latent = fixtures.make_latent(rng, 6)
    return fixtures.make_episode("libero_spatial_no_noops", 0, latent, rng)


def standardize(raw):
    return registry.get("libero_spatial_no_noops").standardize(raw, episode=4)


def assert_names_place(err, *, step, field):
    assert isinstance(err, errors.DataError) and isinstance(err, ValueError)
    assert (err.dataset, err.episode, err.step, err.field) == ("libero_spatial_no_noops", 4, step, field)
    text = str(err)
    assert "libero_spatial_no_noops" in text and "episode 4" in text and repr(field) in text
    assert f"step {step}" in text if step is not None else "step all" in text
    assert pickle.loads(pickle.dumps(err)).field == field


def test_good_raw_episode_standardizes(raw_episode):
    assert len(standardize(raw_episode)) == 6


def test_nan_action(raw_episode):
    raw = copy.deepcopy(raw_episode)
    raw["steps"][3]["action"] = raw["steps"][3]["action"].copy()
    raw["steps"][3]["action"][1] = np.nan
    with pytest.raises(errors.NonFiniteError) as info:
        standardize(raw)
    assert_names_place(info.value, step=3, field="action")


def test_inf_state(raw_episode):
    raw = copy.deepcopy(raw_episode)
    raw["steps"][2]["observation"]["state"] = np.full(8, np.inf, np.float32)
    with pytest.raises(errors.NonFiniteError) as info:
        standardize(raw)
    assert_names_place(info.value, step=2, field="observation/state")


def test_empty_episode(raw_episode):
    with pytest.raises(errors.EmptyEpisodeError) as info:
        standardize({"steps": [], "episode_metadata": raw_episode["episode_metadata"]})
    assert_names_place(info.value, step=None, field="steps")


def test_bridge_episode_too_short_after_dropping_steps():
    rng = np.random.default_rng(1)
    raw = fixtures.make_episode("bridge_orig", 0, fixtures.make_latent(rng, 6), rng)
    raw["steps"] = raw["steps"][:2]
    with pytest.raises(errors.EmptyEpisodeError, match="no steps left of 2"):
        registry.get("bridge_orig").standardize(raw, episode=0)


def test_missing_instruction(raw_episode):
    raw = copy.deepcopy(raw_episode)
    raw["steps"][0]["language_instruction"] = b"   "
    with pytest.raises(errors.MissingFieldError) as info:
        standardize(raw)
    assert_names_place(info.value, step=0, field="language_instruction")


def test_missing_key(raw_episode):
    raw = copy.deepcopy(raw_episode)
    del raw["steps"][5]["observation"]["state"]
    with pytest.raises(errors.MissingFieldError) as info:
        standardize(raw)
    assert_names_place(info.value, step=5, field="observation/state")


def test_wrong_shape(raw_episode):
    raw = copy.deepcopy(raw_episode)
    raw["steps"][1]["action"] = np.zeros(6, np.float32)
    with pytest.raises(errors.ShapeError, match=r"expected shape \(7,\), got \(6,\)") as info:
        standardize(raw)
    assert_names_place(info.value, step=1, field="action")


def test_undecodable_image(raw_episode):
    raw = copy.deepcopy(raw_episode)
    raw["steps"][2]["observation"]["image"] = b"\xff\xd8 not a jpeg"
    episode = standardize(raw)  # images stay encoded until asked for
    with pytest.raises(errors.ImageDecodeError) as info:
        episode.decode_images()
    assert_names_place(info.value, step=2, field="image")


def test_decoded_images_pass_through(raw_episode):
    raw = copy.deepcopy(raw_episode)
    for step in raw["steps"]:
        step["observation"]["image"] = np.asarray(Image.open(io.BytesIO(step["observation"]["image"])))
    episode = standardize(raw)
    assert episode.images.shape == (6, 256, 256, 3) and episode.decode_images() is episode


def test_tfrecord_framing_agrees_with_grains_reader(written):
    import grain

    root, out = written
    path = out["bridge_orig", "tfrecord"].path
    ours = sources.EpisodeSource(path, "train", verify_crc=True)
    theirs = []
    for shard in sorted(path.glob("bridge_orig-train.tfrecord-*")):
        theirs.extend(bytes(r) for r in grain.experimental.TFRecordIterDataset(str(shard)))
    assert theirs == [ours.raw_record(i) for i in range(len(ours))]


def test_tfrecord_records_read_from_many_threads_are_exact(tmp_path):
    from concurrent.futures import ThreadPoolExecutor

    from motionvla_jax.data.sources import TFRecordShards, masked_crc32c

    payloads = [bytes([i % 251]) * (50 + 7 * i) for i in range(200)]
    path = tmp_path / "x.tfrecord"
    with open(path, "wb") as f:
        for data in payloads:
            header = struct.pack("<Q", len(data))
            f.write(header + struct.pack("<I", masked_crc32c(header)) + data + struct.pack("<I", masked_crc32c(data)))
    shards = TFRecordShards([path])
    order = [i for _ in range(12) for i in range(len(payloads))]
    with ThreadPoolExecutor(8) as pool:
        got = list(pool.map(shards.__getitem__, order))
    assert got == [payloads[i] for i in order]
