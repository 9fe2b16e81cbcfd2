"""The pipeline's small parts: step index, skip counter, mixture weights, per-process shards, global batches."""

import logging

import grain
import jax
import numpy as np
import pytest
from jax.sharding import PartitionSpec

from motionvla_jax.batch import Batch
from motionvla_jax.data import errors, index, mixture, order, sharding, skips
from motionvla_jax.data.episode import StandardEpisode
from motionvla_jax.data.resolved import resolve_datasets
from motionvla_jax.data.sources import StandardSource
from motionvla_jax.motion import MotionInputError
from motionvla_jax.parallel.mesh import make_mesh


def _reference_rows(lengths):
    rows = []
    for episode, length in enumerate(lengths):
        for step in range(length):
            rows.append((episode, step))
    return np.array(rows, dtype=np.int32).reshape(-1, 2)


@pytest.mark.parametrize("lengths", [[3, 0, 2, 5], [1], [0, 0, 4], [7, 1, 1, 0, 2]])
def test_rows_from_lengths_equals_per_step_loop(lengths):
    np.testing.assert_array_equal(index.rows_from_lengths(np.array(lengths)), _reference_rows(lengths))


def _episode(t=4, **kw):
    args = dict(dataset="toy", episode=0, instruction="pick the cup", images=tuple(b"x" for _ in range(t)),
                actions=np.zeros((t, 7), np.float32), states=None, fps=10.0)
    args.update(kw)
    return StandardEpisode(**args)


def _loader(episode):
    if episode == 1:
        bad = np.zeros((3, 7), np.float32)
        bad[2, 4] = np.nan
        return _episode(3, actions=bad, episode=episode)
    if episode == 2:
        return _episode(2, instruction="  ", episode=episode)
    if episode == 3:
        return _episode(0, episode=episode)
    return _episode(episode + 2, episode=episode)


def test_build_index_skips_and_counts_bad_episodes():
    counter = skips.SkipCounter(["toy"])
    built = index.build_index("toy", 5, _loader, skips=counter)
    np.testing.assert_array_equal(built.episode_lengths, [2, 0, 0, 0, 6])
    np.testing.assert_array_equal(built.rows, _reference_rows([2, 0, 0, 0, 6]))
    assert built.num_episodes == 2 and len(built) == 8
    assert counter.counts() == {("toy", "empty_episode"): 1, ("toy", "missing_instruction"): 1,
                                ("toy", "non_finite"): 1}


def test_build_index_strict_raises_with_location():
    with pytest.raises(errors.NonFiniteError, match=r"dataset 'toy', episode 1, step 2, field 'action'"):
        index.build_index("toy", 5, _loader, skips=skips.SkipCounter(["toy"]), strict=True)


def test_skip_counter_dense_state_and_logs(caplog):
    counter = skips.SkipCounter(["a", "b"])
    dense = skips.dense_counts([(1, "undecodable_image"), (1, "undecodable_image"), (0, "non_finite")], 2)
    counter.add_dense(dense)
    counter.add("a", "empty_episode", 3)
    assert counter.get("b", "undecodable_image") == 2 and counter.total() == 6 and counter.total("a") == 4
    restored = skips.SkipCounter(["a", "b"])
    restored.load_state(counter.to_state())
    assert restored.counts() == counter.counts()
    with caplog.at_level(logging.INFO, logger="motionvla_jax.data.skips"):
        counter.log()
    assert "b: undecodable_image=2" in caplog.text and "skipped 6" in caplog.text
    with pytest.raises(ValueError, match="unknown skip reason"):
        counter.add("a", "bored")
    with pytest.raises(ValueError, match="shape"):
        counter.add_dense(np.zeros((3, len(skips.REASONS))))


def test_reason_of_maps_every_error_class():
    where = dict(dataset="d", episode=0)
    assert skips.reason_of(errors.ImageDecodeError("x", **where)) == "undecodable_image"
    assert skips.reason_of(errors.MissingFieldError("x", field="language_instruction", **where)) == \
        "missing_instruction"
    assert skips.reason_of(errors.MissingFieldError("x", field="observation/state", **where)) == "missing_field"
    assert skips.reason_of(errors.ShapeError("x", **where)) == "bad_shape"
    assert skips.reason_of(errors.UnknownDatasetError("nope")) == "unknown_dataset"
    assert skips.reason_of(skips.PromptTooLongError("x", **where)) == "prompt_too_long"
    assert skips.reason_of(MotionInputError("x")) == "motion_label_error"


def test_mixture_weights_balance_by_size():
    np.testing.assert_allclose(mixture.mixture_weights([1.0, 1.0], [100, 300]), [0.25, 0.75])
    np.testing.assert_allclose(mixture.mixture_weights([1.0, 2.0], [100, 300], balance=False), [1 / 3, 2 / 3])
    np.testing.assert_allclose(mixture.mixture_weights([0.1, 1.0, 2.0], [50, 10, 10]), [5 / 35, 10 / 35, 20 / 35])
    with pytest.raises(ValueError, match="at least one step"):
        mixture.mixture_weights([1.0], [0])
    with pytest.raises(ValueError, match="non-negative"):
        mixture.mixture_weights([-1.0, 1.0], [1, 1])


def test_mix_follows_the_probabilities():
    a = grain.MapDataset.source(np.zeros(7, np.int32)).repeat()
    b = grain.MapDataset.source(np.ones(5, np.int32)).repeat()
    c = grain.MapDataset.source(np.full(3, 2, np.int32)).repeat()
    mixed = mixture.mix([a, b, c], [0.5, 0.3, 0.2])
    picks = np.array([mixed[i] for i in range(1000)])
    np.testing.assert_allclose(np.bincount(picks) / 1000, [0.5, 0.3, 0.2], atol=0.005)
    assert mixture.mix([a, b], [1.0, 0.0]) is a


def test_process_shards_are_disjoint_and_cover():
    ds = grain.MapDataset.range(23)
    shards = [list(sharding.process_shard(ds, i, 3)) for i in range(3)]
    assert sorted(sum(shards, [])) == list(range(23))
    assert all(set(s).isdisjoint(t) for k, s in enumerate(shards) for t in shards[k + 1:])
    with pytest.raises(ValueError, match="process_index"):
        sharding.process_shard(ds, 3, 3)


def _batch(b=8, length=5):
    rng = np.random.default_rng(0)
    return Batch(images=rng.integers(0, 255, (b, 4, 4, 3), dtype=np.uint8),
                 tokens=rng.integers(0, 100, (b, length), dtype=np.int32),
                 lengths=np.full(b, length, np.int32), loss_mask=rng.random((b, length)) > 0.5,
                 actions=rng.random((b, 7), dtype=np.float32), motion_codes=np.ones((b, 6), np.int8),
                 dataset_index=np.arange(b, dtype=np.int32))


@pytest.mark.parametrize("shape,names,spec", [((8,), ("data",), PartitionSpec("data")),
                                              ((2, 4), ("data", "model"), PartitionSpec("data")),
                                              ((2, 2, 2), ("data", "fsdp", "model"),
                                               PartitionSpec(("data", "fsdp")))])
def test_to_global_shards_the_batch_axis(shape, names, spec):
    assert jax.device_count() == 8
    mesh = make_mesh(shape, names)
    local = _batch()
    out = sharding.to_global(local, mesh)
    for leaf, ref in zip(jax.tree.leaves(out), jax.tree.leaves(local)):
        assert isinstance(leaf, jax.Array) and leaf.shape == ref.shape and leaf.dtype == ref.dtype
        assert leaf.sharding.spec[0] == spec[0]
        np.testing.assert_array_equal(np.asarray(leaf), ref)
    with pytest.raises(ValueError, match="not divisible"):
        sharding.to_global(_batch(b=3), mesh)
    with pytest.raises(ValueError, match="none of the batch axes"):
        sharding.batch_spec(make_mesh((8,), ("model",)))


def _reference_block_order(lengths, block, rng):
    """Loop version: the same draws, then rows grouped block by block and sorted by their key."""
    starts = {}
    row = 0
    for episode, length in enumerate(lengths):
        starts[episode] = row
        row += length
    present = [e for e, length in enumerate(lengths) if length > 0]
    permutation = rng.permutation(len(present))
    episodes = [present[i] for i in permutation]
    laid_out = []  # (block, row id) in the permuted episode order
    for position, episode in enumerate(episodes):
        for step in range(lengths[episode]):
            laid_out.append((position // block, starts[episode] + step))
    keys = rng.random(len(laid_out))
    order = []
    for b in sorted({blk for blk, _ in laid_out}):
        members = [(keys[i], r) for i, (blk, r) in enumerate(laid_out) if blk == b]
        order.extend(r for _, r in sorted(members))
    return np.array(order, dtype=np.int64)


@pytest.mark.parametrize("lengths,block", [([3, 0, 4, 2, 5], 2), ([6, 1, 1, 7], 1), ([2, 3, 4], 10),
                                           ([5] * 9 + [0, 3], 4)])
def test_block_shuffle_order_equals_per_step_reference(lengths, block):
    for seed in range(3):
        fast = order.block_shuffle_order(np.array(lengths), block, np.random.default_rng(seed))
        ref = _reference_block_order(lengths, block, np.random.default_rng(seed))
        np.testing.assert_array_equal(fast, ref)
        assert sorted(fast.tolist()) == list(range(sum(lengths)))


def test_block_shuffle_dataset_keeps_blocks_together_and_reshuffles_epochs():
    lengths = np.array([4] * 12)
    rows = index.rows_from_lengths(lengths)
    ds = order.BlockShuffleMapDataset(rows, lengths, block_episodes=3, seed=5)
    epoch0 = [tuple(ds[i]) for i in range(48)]
    epoch1 = [tuple(ds[i]) for i in range(48, 96)]
    assert sorted(epoch0) == sorted(epoch1) == sorted(map(tuple, rows.tolist())) and epoch0 != epoch1
    for start in range(0, 48, 12):  # each block of 3 episodes x 4 steps is contiguous in the order
        assert len({episode for episode, _ in epoch0[start:start + 12]}) == 3
    assert epoch0 != sorted(epoch0)
    import pickle

    again = pickle.loads(pickle.dumps(ds))
    assert [tuple(again[i]) for i in range(96)] == epoch0 + epoch1
    with pytest.raises(ValueError, match="add up"):
        order.BlockShuffleMapDataset(rows, lengths[:-1], 3, 0)


class CountingSource(StandardSource):
    """The real registry source, counting the episodes it is asked for."""

    reads = 0

    def __getitem__(self, index):
        CountingSource.reads += 1
        return super().__getitem__(index)


def test_index_is_cached_on_disk_and_reused(tmp_path):
    from motionvla_jax.data import fixtures, index_cache, pipeline, records

    fixtures.write_fixture("viola", tmp_path, num_episodes=3, seed=2)
    config = pipeline.PipelineConfig(datasets=("viola",), data_dir=str(tmp_path), seq_len=96, log_every_s=3600.0)
    source = CountingSource("viola", tmp_path, "train")
    first = resolve_datasets(config, skips.SkipCounter(["viola"]), {"viola": source})[0].plan
    assert CountingSource.reads == 3
    path = index_cache.cache_file(source, "train", records.motion_signal_code("states"))
    assert path is not None and path.is_file() and path.parent == source.raw.path
    again = resolve_datasets(config, skips.SkipCounter(["viola"]), {"viola": source})[0].plan
    assert CountingSource.reads == 3  # nothing read the second time
    np.testing.assert_array_equal(again.index.rows, first.index.rows)
    np.testing.assert_array_equal(again.motion_q01, first.motion_q01)
    np.testing.assert_array_equal(again.motion_q99, first.motion_q99)
    path.write_bytes(b"damaged")  # a broken cache is rebuilt, not trusted
    rebuilt = resolve_datasets(config, skips.SkipCounter(["viola"]), {"viola": source})[0].plan
    assert CountingSource.reads == 6
    np.testing.assert_array_equal(rebuilt.index.rows, first.index.rows)
