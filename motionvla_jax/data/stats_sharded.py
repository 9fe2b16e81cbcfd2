"""Dataset statistics computed by every process of a job over its own episodes, merged to the exact whole-data result.

Process ``i`` of ``n`` reads episodes ``i, i + n, ...`` (``shard_indices``). Pass 1 keeps, per field (``action``,
``proprio``, ``state``) and dimension, the count, moments, min/max and a histogram of the top key digit
(``data.quantiles``); these add up exactly across processes. The ranks of q01/q99 then name one histogram bin each;
the next pass gathers only the values in those bins (or counts their next digit where a bin is still larger than
``gather_limit``) and selects the order statistics, interpolated as ``np.quantile`` does. A process keeps its own
values between passes while they fit ``keep_limit`` (no second read); beyond that it reads its episodes again, so
memory per host stays bounded whatever the dataset's size. One process runs the same passes with itself as the
only peer.

The exchange is jax's multi-host allgather (``jax.experimental.multihost_utils``), carried as raw bytes so float64
and int64 survive without jax's x64 mode: it needs nothing but the process group the job has already joined, where
an exchange through files would need a directory every host can write and see, which a TPU pod reading from an
object store does not have.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterable, Iterator

import numpy as np

from motionvla_jax.data import quantiles as Q

QUANTILES = (0.01, 0.99)
KEEP_LIMIT = 1 << 23  # values (float64) a process holds between passes before it reads its episodes again
GATHER_LIMIT = 1 << 20  # values of one bin, all processes together, gathered to select an order statistic

Gather = Callable[[np.ndarray], list[np.ndarray]]
Episode = dict[str, np.ndarray | None]


def shard_indices(num_episodes: int, process_index: int, process_count: int) -> range:
    """The episodes process ``process_index`` of ``process_count`` reads: every ``process_count``-th one."""
    return range(process_index, num_episodes, process_count)


def single_process(array: np.ndarray) -> list[np.ndarray]:
    """The exchange of a job of one process."""
    return [np.asarray(array)]


def jax_gather(array: np.ndarray) -> list[np.ndarray]:
    """Every process's ``array`` (same dtype and trailing shape, any length), in process order, through jax's
    allgather of bytes (lengths first, then the bytes padded to the longest)."""
    import jax
    from jax.experimental import multihost_utils

    if jax.process_count() == 1:
        return single_process(array)
    array = np.ascontiguousarray(array)
    raw = array.reshape(-1).view(np.uint8)
    lengths = np.asarray(multihost_utils.process_allgather(np.asarray([raw.size], np.int32))).reshape(-1)
    padded = np.zeros(int(lengths.max()), np.uint8)
    padded[:raw.size] = raw
    everyone = np.asarray(multihost_utils.process_allgather(padded)).reshape(len(lengths), -1)
    tail = array.shape[1:]
    return [everyone[i, :int(n)].copy().view(array.dtype).reshape((-1, *tail)) for i, n in enumerate(lengths)]


def default_gather() -> Gather:
    """jax's exchange where this process has joined a group of several (jax is then imported), else none."""
    jax = sys.modules.get("jax")
    if jax is not None and jax.process_count() > 1:
        return jax_gather
    return single_process


def _sum(gather: Gather, array: np.ndarray) -> np.ndarray:
    return np.sum(gather(np.asarray(array)[None]), axis=0)[0]


class _Field:
    """One field's pass-1 state on this process."""

    def __init__(self, dims: int, keep: bool):
        self.dims = dims
        self.moments = Q.Moments.of(np.zeros((0, dims)))
        self.histogram = np.zeros((dims, 1 << Q.DIGIT_BITS), np.int64)
        self.kept: list[np.ndarray] | None = [] if keep else None
        self.kept_size = 0

    def add(self, values: np.ndarray, keep_limit: int) -> None:
        self.moments = self.moments.merge(Q.Moments.of(values))
        self.histogram += Q.digit_histograms(values, [Q.Target(d, 0) for d in range(self.dims)])
        if self.kept is not None:
            self.kept.append(values)
            self.kept_size += values.size
            if self.kept_size > keep_limit:
                self.kept = None  # too many to hold: the later passes read the episodes again


def sharded_summaries(read: Callable[[int], Iterable[Episode]], names: tuple[str, ...], *, gather: Gather | None = None,
                      quantiles: tuple[float, ...] = QUANTILES, keep_limit: int = KEEP_LIMIT,
                      gather_limit: int = GATHER_LIMIT) -> tuple[dict[str, dict], int, dict[str, int]]:
    """Per field, ``summarize``'s dict (mean, std, max, min and the quantiles as ``q01``/``q99``) over the episodes
    of every process, the number of episodes read by all and each field's number of values (rows).

    ``read(pass_number)`` yields this process's episodes as ``{field: [T, D] values or None}`` over the fields
    ``names`` (called again for a
    later pass where this process's values did not fit ``keep_limit``). Every process must call this together
    (``gather`` is a collective; default: ``default_gather()``).
    """
    gather = gather or default_gather()
    fields: dict[str, _Field] = {}
    episodes = 0
    for episode in read(1):
        episodes += 1
        for name, values in episode.items():
            if values is None:
                continue
            if name not in names:
                raise ValueError(f"field {name!r} is not one of {names}")
            values = np.asarray(values, np.float64)
            if values.ndim != 2:
                raise ValueError(f"{name}: expected [T, D] values, got shape {values.shape}")
            field = fields.setdefault(name, _Field(values.shape[1], keep=True))
            if values.shape[1] != field.dims:
                raise ValueError(f"{name}: vectors of different lengths {sorted({field.dims, values.shape[1]})} "
                                 f"across episodes")
            if not np.all(np.isfinite(values)):
                raise ValueError(f"{name}: non-finite value (NaN or inf) in dimension "
                                 f"{int(np.nonzero(~np.isfinite(values).all(0))[0][0])}")
            field.add(values, keep_limit)

    # Which fields exist (and how wide) anywhere: a process whose shard lacks one still takes part in its merge.
    widths = np.asarray([fields[n].dims if n in fields else 0 for n in names], np.int64)
    for name, seen in zip(names, np.stack(gather(widths)).T):
        present = sorted(set(seen.tolist()) - {0})
        if len(present) > 1:
            raise ValueError(f"{name}: vectors of different lengths {present} across processes")
        if present:
            fields.setdefault(name, _Field(present[0], keep=True))
    names = [n for n in names if n in fields]
    episodes = int(_sum(gather, np.asarray([episodes], np.int64))[0])

    merged = {}
    for name in names:
        field = fields[name]
        moments = Q.Moments.of(np.zeros((0, field.dims)))
        for count, mean, m2, lo, hi in _gather_moments(gather, field.moments):
            moments = moments.merge(Q.Moments(count, mean, m2, lo, hi))
        merged[name] = (moments, _sum(gather, field.histogram))

    # The order statistics to find: per field, dimension and quantile, the two ranks around its virtual index.
    targets: list[tuple[str, Q.Target]] = []
    positions: dict[str, list[tuple[int, int, float]]] = {}
    for name in names:
        moments, _ = merged[name]
        positions[name] = [Q.quantile_positions(moments.count, q) for q in quantiles]
        ranks = sorted({r for lower, upper, _ in positions[name] for r in (lower, upper)})
        targets += [(name, Q.Target(d, r)) for d in range(fields[name].dims) for r in ranks]
    found = _select(targets, [merged[n][1] for n in names], names, fields, read, gather, gather_limit)

    out = {}
    for name in names:
        moments, _ = merged[name]
        entry = {"mean": moments.mean.tolist(), "std": moments.std().tolist(), "max": moments.maximum.tolist(),
                 "min": moments.minimum.tolist()}
        for q, (lower, upper, weight) in zip(quantiles, positions[name]):
            entry[f"q{round(q * 100):02d}"] = [
                Q.interpolate(found[name, d, lower], found[name, d, upper], weight) for d in range(fields[name].dims)]
        out[name] = entry
    return out, episodes, {name: merged[name][0].count for name in names}


def _select(targets, histograms, names, fields, read, gather, gather_limit) -> dict[tuple[str, int, int], float]:
    """Each target's value: refine by merged histograms until its bin fits ``gather_limit``, then gather and pick."""
    level0 = {name: histograms[i] for i, name in enumerate(names)}
    pending = []  # (field, original rank, narrowed target, values in its bin)
    for name, target in targets:
        (narrowed,), counts = Q.refine([target], level0[name][target.dim][None])
        pending.append((name, target.rank, narrowed, int(counts[0])))
    found: dict[tuple[str, int, int], float] = {}
    pass_number = 1
    while pending:
        for name, rank, target, _ in pending:  # a bin of one key: every value in it is the same
            if Q.settled(target) is not None:
                found[name, target.dim, rank] = Q.settled(target)
        pending = [p for p in pending if (p[0], p[2].dim, p[1]) not in found]
        if not pending:
            break
        pass_number += 1
        small = [p for p in pending if p[3] <= gather_limit]
        large = [p for p in pending if p[3] > gather_limit]
        chunks = {i: [] for i in range(len(small))}
        counts = np.zeros((len(large), 1 << Q.DIGIT_BITS), np.int64)
        for values in _values(fields, read, pass_number):
            for i, (name, _, target, _) in enumerate(small):
                if name in values:
                    chunks[i].append(Q.candidates(values[name], target))
            for i, (name, _, target, _) in enumerate(large):
                if name in values:
                    counts[i] += Q.digit_histograms(values[name], [target])[0]
        for i, (name, rank, target, _) in enumerate(small):
            mine = np.concatenate(chunks[i]) if chunks[i] else np.zeros(0, np.float64)
            found[name, target.dim, rank] = Q.select(gather(mine), target)
        if large:
            counts = _sum(gather, counts)
            narrowed, sizes = Q.refine([p[2] for p in large], counts)
            pending = [(p[0], p[1], t, int(n)) for p, t, n in zip(large, narrowed, sizes)]
        else:
            pending = []
    return found


def _values(fields: dict[str, _Field], read, pass_number: int) -> Iterator[dict[str, np.ndarray]]:
    """This process's values again: from memory where every field kept them, else from a new read."""
    if all(f.kept is not None for f in fields.values()):
        longest = max((len(f.kept) for f in fields.values()), default=0)
        for i in range(longest):
            yield {name: f.kept[i] for name, f in fields.items() if i < len(f.kept)}
        return
    for episode in read(pass_number):
        yield {name: np.asarray(v, np.float64) for name, v in episode.items() if v is not None and name in fields}


def _gather_moments(gather: Gather, moments: Q.Moments):
    packed = np.concatenate([[moments.count], moments.mean, moments.m2, moments.minimum, moments.maximum])
    dims = moments.mean.size
    for row in gather(packed.astype(np.float64)[None]):
        row = row[0]
        yield (int(row[0]), row[1:1 + dims], row[1 + dims:1 + 2 * dims], row[1 + 2 * dims:1 + 3 * dims],
               row[1 + 3 * dims:])


def process_shard() -> tuple[int, int]:
    """(process index, process count) of the job this process has joined (jax imported only where it already is)."""
    jax = sys.modules.get("jax")
    return (jax.process_index(), jax.process_count()) if jax is not None else (0, 1)


def total(count: int, gather: Gather | None = None) -> int:
    """``count`` summed over the processes (e.g. skipped episodes)."""
    return int(_sum(gather or default_gather(), np.asarray([count], np.int64))[0])


def statistics_entry(read: Callable[[int], Iterable[Episode]], mask: tuple[bool, ...], *,
                     gather: Gather | None = None, **limits) -> dict:
    """One dataset's entry in OpenVLA's shape (``action`` with ``mask``, ``proprio``, ``state`` where episodes have
    proprio vectors, transition and trajectory counts) from episodes ``{"action", "proprio", "state"}`` read by
    every process of the job; equal to ``data.stats.compute_statistics`` over all of them at once."""
    summaries, episodes, rows = sharded_summaries(read, ("action", "proprio", "state"), gather=gather, **limits)
    if "action" not in summaries:
        raise ValueError("no episodes to compute statistics from")
    action = summaries["action"]
    if len(mask) != len(action["q01"]):
        raise ValueError(f"mask has {len(mask)} entries for {len(action['q01'])} action dims")
    dims = len(action["q01"])
    # Datasets without an EEF state get zero proprio statistics, as OpenVLA stores them.
    zeros = {key: [0.0] * dims for key in ("mean", "std", "max", "min", "q01", "q99")}
    entry = {"action": {**action, "mask": list(mask)}, "proprio": summaries.get("proprio", zeros),
             "num_transitions": rows["action"], "num_trajectories": episodes}
    if "state" in summaries:
        entry["state"] = summaries["state"]
    return entry

