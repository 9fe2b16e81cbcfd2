"""The exact sharded quantiles (data.quantiles, data.stats_sharded) against np.quantile over the whole data."""

import threading

import numpy as np
import pytest

from motionvla_jax.data import quantiles as Q
from motionvla_jax.data import stats_sharded as S


def _data(rng, n, dims=4):
    values = rng.normal(size=(n, dims)) * rng.choice([1e-3, 1.0, 1e3], size=dims)
    values[:, 1] = 1.0 + 0.05 * rng.random(n)  # all in one bin of the top key digit: found by refining
    values[rng.random(n) < 0.3, 0] = 0.25  # many ties in one dimension
    values[:, -1] = np.round(values[:, -1])  # few distinct values, negative ones included
    return values.astype(np.float32).astype(np.float64)


def test_order_keys_sort_like_values_and_invert():
    rng = np.random.default_rng(0)
    values = np.concatenate([rng.normal(size=500) * 10.0 ** rng.integers(-30, 30, 500), [0.0, -1e-300, 1e300,
                                                                                        -np.inf, np.inf]])
    keys = Q.order_keys(values)
    assert np.array_equal(np.argsort(keys, kind="stable"), np.argsort(values, kind="stable"))
    assert np.array_equal(Q.key_values(keys), values)


@pytest.mark.parametrize("n", [1, 2, 3, 7, 100, 101, 1000])
@pytest.mark.parametrize("q", [0.0, 0.01, 0.5, 0.99, 1.0, 0.123456789])
def test_positions_and_interpolation_are_numpys(n, q):
    rng = np.random.default_rng(n)
    values = np.sort(rng.normal(size=n) * 3.0)
    lower, upper, weight = Q.quantile_positions(n, q)
    assert Q.interpolate(values[lower], values[upper], weight) == np.quantile(values, q)


def _reader(parts):
    def read(pass_number):
        read.passes.append(pass_number)
        for values in parts:
            yield {"action": values}
    read.passes = []
    return read


@pytest.mark.parametrize("keep_limit, gather_limit", [(10**9, 10**9), (0, 10**9), (0, 5)])
def test_one_reader_equals_numpy_in_memory_rereading_and_refining(keep_limit, gather_limit):
    rng = np.random.default_rng(1)
    parts = [_data(rng, int(rng.integers(1, 60))) for _ in range(25)]
    read = _reader(parts)
    out, episodes, rows = S.sharded_summaries(read, ("action",), gather=S.single_process, keep_limit=keep_limit,
                                        gather_limit=gather_limit)
    whole = np.concatenate(parts)
    assert episodes == 25 and rows == {"action": len(np.concatenate(parts))}
    for q, key in ((0.01, "q01"), (0.99, "q99")):
        assert out["action"][key] == np.quantile(whole, q, axis=0).tolist()
    assert out["action"]["min"] == whole.min(0).tolist() and out["action"]["max"] == whole.max(0).tolist()
    np.testing.assert_allclose(out["action"]["mean"], whole.mean(0), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(out["action"]["std"], whole.std(0), rtol=1e-9, atol=1e-12)
    # Values kept in memory: one read; otherwise a read per pass, and small bins a refinement pass more.
    if keep_limit:
        assert read.passes == [1]
    elif gather_limit > whole.size:
        assert read.passes == [1, 2]
    else:  # bins larger than 5 values are counted again by their next digit before anything is gathered
        assert len(read.passes) >= 3


def test_threads_as_readers_merge_to_numpy():
    """Four readers exchanging through a barrier (the shape of jax's allgather) over disjoint episode shards."""
    rng = np.random.default_rng(2)
    parts = [_data(rng, int(rng.integers(1, 40))) for _ in range(13)]
    count = 4
    barrier, slots, results = threading.Barrier(count), [None] * count, [None] * count

    def gather_for(i):
        def gather(array):
            slots[i] = np.asarray(array)
            barrier.wait()
            everyone = list(slots)
            barrier.wait()
            return everyone
        return gather

    def run(i):
        shard = [parts[k] for k in S.shard_indices(len(parts), i, count)]
        results[i] = S.sharded_summaries(_reader(shard), ("action", "state"), gather=gather_for(i),
                                         keep_limit=0, gather_limit=3)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(count)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    whole = np.concatenate(parts)
    for out, episodes, _ in results:
        assert episodes == 13 and set(out) == {"action"}
        assert out["action"]["q01"] == np.quantile(whole, 0.01, axis=0).tolist()
        assert out["action"]["q99"] == np.quantile(whole, 0.99, axis=0).tolist()


def test_bad_values_are_refused_with_the_field():
    with pytest.raises(ValueError, match="action: non-finite value .* dimension 1"):
        S.sharded_summaries(_reader([np.array([[0.0, np.nan]])]), ("action",), gather=S.single_process)
    with pytest.raises(ValueError, match="different lengths"):
        S.sharded_summaries(_reader([np.zeros((2, 3)), np.zeros((2, 4))]), ("action",), gather=S.single_process)
