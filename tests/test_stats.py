"""Statistics equal numpy on the same standardized data, the cache, the OpenVLA file shape, and normalization."""

import io
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from motionvla_jax.cli import main
from motionvla_jax.data import fixtures, sources, stats
from motionvla_jax.data.normalize import normalize_actions, unnormalize_actions


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("stats")
    fixtures.write_fixture("jaco_play", root, num_episodes=4, seed=1)
    fixtures.write_fixture("bridge_orig", root, num_episodes=3, seed=2)
    return root


@pytest.mark.parametrize("name", ["jaco_play", "bridge_orig"])
def test_statistics_match_numpy_on_the_standardized_episodes(data_dir, tmp_path, name):
    entry = stats.dataset_statistics(name, data_dir, cache_dir=tmp_path, stream=io.StringIO())
    source = sources.open_dataset(name, data_dir, "all")
    episodes = [source[i] for i in range(len(source))]
    actions = np.concatenate([e.actions for e in episodes]).astype(np.float64)
    states = np.concatenate([e.states for e in episodes]).astype(np.float64)
    assert entry["num_trajectories"] == len(episodes) == (5 if name == "jaco_play" else 4)
    assert entry["num_transitions"] == len(actions)
    for key, fn in [("mean", np.mean), ("std", np.std), ("min", np.min), ("max", np.max)]:
        np.testing.assert_allclose(entry["action"][key], fn(actions, axis=0), rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(entry["proprio"][key], fn(states, axis=0), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(entry["action"]["q01"], np.quantile(actions, 0.01, axis=0), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(entry["action"]["q99"], np.quantile(actions, 0.99, axis=0), rtol=1e-6, atol=1e-9)
    assert entry["action"]["mask"] == [True] * 6 + [False]
    assert entry["num_skipped_episodes"] == 0


def test_cache_is_reused_and_keyed_by_the_dataset(data_dir, tmp_path):
    out = io.StringIO()
    first = stats.dataset_statistics("jaco_play", data_dir, cache_dir=tmp_path, stream=out)
    files = list(tmp_path.glob("dataset_statistics_*.json"))
    assert len(files) == 1 and "stats jaco_play: 100%" in out.getvalue() and "5/5" in out.getvalue()
    # A doctored cache file is what a second call returns: proof that it did not recompute.
    doctored = {**first, "num_transitions": -1}
    files[0].write_text(json.dumps(doctored))
    again = io.StringIO()
    assert stats.dataset_statistics("jaco_play", data_dir, cache_dir=tmp_path, stream=again) == doctored
    assert "cached" in again.getvalue()
    assert stats.dataset_statistics("jaco_play", data_dir, cache_dir=tmp_path, use_cache=False,
                                    stream=io.StringIO()) == first
    # Another split or another dataset gets another key.
    stats.dataset_statistics("jaco_play", data_dir, split="train", cache_dir=tmp_path, stream=io.StringIO())
    stats.dataset_statistics("bridge_orig", data_dir, cache_dir=tmp_path, stream=io.StringIO())
    assert len(list(tmp_path.glob("dataset_statistics_*.json"))) == 3


def test_default_cache_lives_beside_the_dataset(data_dir):
    stats.dataset_statistics("bridge_orig", data_dir, stream=io.StringIO())
    assert len(list((data_dir / "bridge_orig" / "1.0.0").glob("dataset_statistics_*.json"))) == 1


def test_bad_episodes_raise_or_are_counted(tmp_path):
    fixtures.write_fixture("bridge_orig", tmp_path, num_episodes=2, seed=3, num_steps=(5, 6))
    import shutil

    from motionvla_jax.data.errors import EmptyEpisodeError

    # Rewrite one episode with 2 steps: Bridge drops its first and last step, which leaves nothing.
    path = tmp_path / "bridge_orig" / "1.0.0"
    rng = np.random.default_rng(0)
    short = fixtures.make_episode("bridge_orig", 0, fixtures.make_latent(rng, 5), rng)
    short["steps"] = short["steps"][:2]
    source = sources.EpisodeSource(path)
    from motionvla_jax.data.schemas import RAW_SCHEMAS, to_tfds_features
    from array_record.python.array_record_module import ArrayRecordWriter

    features = to_tfds_features(RAW_SCHEMAS["bridge_orig"])
    shard = sorted(path.glob("bridge_orig-train.array_record-*"))[0]
    records = [features.serialize_example(short)] + [features.serialize_example(_plain(source[1]))]
    shard.unlink()
    writer = ArrayRecordWriter(str(shard), "group_size:1")
    for record in records:
        writer.write(record)
    writer.close()
    with pytest.raises(EmptyEpisodeError, match="episode 0"):
        stats.dataset_statistics("bridge_orig", tmp_path, split="train", cache_dir=tmp_path, stream=io.StringIO())
    entry = stats.dataset_statistics("bridge_orig", tmp_path, split="train", cache_dir=tmp_path,
                                     skip_bad_episodes=True, stream=io.StringIO())
    assert entry["num_skipped_episodes"] == 1 and entry["num_trajectories"] == 1
    # The skipping run's cache must not let a later strict call pass over the bad episode.
    with pytest.raises(EmptyEpisodeError, match="episode 0"):
        stats.dataset_statistics("bridge_orig", tmp_path, split="train", cache_dir=tmp_path, stream=io.StringIO())
    shutil.rmtree(path)


def _plain(raw):
    """A read-back episode as writable input: steps as a list, text as str."""
    def conv(x):
        if isinstance(x, dict):
            return {k: conv(v) for k, v in x.items()}
        if isinstance(x, bytes):
            try:
                return x.decode()
            except UnicodeDecodeError:
                return x  # encoded image
        return x
    return {"steps": [conv(s) for s in raw["steps"]], "episode_metadata": conv(raw["episode_metadata"])}


def test_cli_writes_dataset_statistics_json_in_openvla_shape(data_dir, tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    assert main(["data", "stats", "jaco_play", "--data-dir", str(data_dir), "--out", str(out)]) == 0
    written = stats.load_dataset_statistics(out)
    assert set(written) == {"jaco_play"}
    entry = written["jaco_play"]
    assert set(entry) >= {"action", "proprio", "num_transitions", "num_trajectories"}
    assert set(entry["action"]) == {"mean", "std", "max", "min", "q01", "q99", "mask"}
    assert main(["data", "stats", "jaco", "--data-dir", str(data_dir)]) == 2
    assert "unknown dataset 'jaco'" in capsys.readouterr().err
    assert main(["data", "stats", "viola", "--data-dir", str(data_dir)]) == 2
    assert "viola/{0.1.0}" in capsys.readouterr().err


def test_compute_statistics_errors():
    with pytest.raises(ValueError, match="no episodes"):
        stats.compute_statistics([])
    with pytest.raises(ValueError, match="mask has 6 entries"):
        stats.compute_statistics([(np.zeros((3, 7)), None)], mask=(True,) * 6)


# --- normalization against a per-value reference ------------------------------------------------------------------

def normalize_reference(x, lo, hi, lo_all, hi_all, mask):
    out = []
    for d, v in enumerate(x):
        if not mask[d]:
            out.append(v)
        elif lo_all[d] == hi_all[d]:
            out.append(0.0)
        else:
            out.append(min(1.0, max(-1.0, 2 * (v - lo[d]) / (hi[d] - lo[d] + 1e-8) - 1)))
    return out


STATS = {"q01": [-0.5, -1.0, 0.0, 0.0, -2.0, 0.1, 0.0], "q99": [0.5, 1.0, 2.0, 0.0, 2.0, 0.2, 1.0],
         "min": [-0.6, -1.2, -0.1, 0.0, -3.0, 0.0, 0.0], "max": [0.6, 1.1, 2.1, 0.0, 3.0, 0.3, 1.0],
         "mask": [True] * 6 + [False]}


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-3, 3, allow_nan=False, width=32), min_size=7, max_size=7))
def test_normalize_matches_reference(x):
    ours = normalize_actions(np.array([x], np.float32), STATS)[0]
    ref = normalize_reference(np.float32(x), *(np.float32(STATS[k]) for k in ("q01", "q99", "min", "max")),
                              STATS["mask"])
    np.testing.assert_allclose(ours, ref, atol=1e-6)


def test_normalize_clips_zeroes_constant_dims_and_inverts():
    x = np.array([[0.25, 5.0, 1.0, 0.0, -9.0, 0.15, 1.0]], np.float32)
    n = normalize_actions(x, STATS)
    np.testing.assert_allclose(n, [[0.5, 1.0, 0.0, 0.0, -1.0, 0.0, 1.0]], atol=1e-6)
    back = unnormalize_actions(n, STATS)
    np.testing.assert_allclose(back[0, [0, 2, 5, 6]], x[0, [0, 2, 5, 6]], atol=1e-6)
    np.testing.assert_allclose(back[0, [1, 4]], [1.0, -2.0], atol=1e-6)  # clipped to the q01/q99 bounds
    with pytest.raises(ValueError, match="lack 'q99'"):
        normalize_actions(x, {"q01": STATS["q01"], "min": STATS["min"], "max": STATS["max"]})
