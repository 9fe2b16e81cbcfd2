"""The training input pipeline on grain: step index -> shuffle -> mixture -> load/label/augment/tokenize -> Batch.

Shape of the pipeline (all ``MapDataset`` stages are random access, so the iterator state is a few integers)::

    per dataset: block-shuffled step rows .repeat()                  episodes globally, steps within blocks (order.py)
    mix(datasets, weights x sizes)                                   OpenVLA's size-balanced mixture
    .random_map(SampleLoader)                                        per-record RNG from (seed, position)
    [process_index::process_count]                                   this host's shard
    .to_iter_dataset() -> mp_prefetch(W) -> FoldSkips -> .batch(B) -> ToBatch

Workers compute records, not batches, and grain interleaves them back in order, so the batches are the same for
any ``num_workers``; an iterator state saved with one worker count restores into another (``set_state``
converts it), and a script that would start workers from unguarded top-level code is refused.

``build_pipeline`` first resolves every dataset once (resolved.py: its spec, source, statistics and labeler, handed
down from there), indexes it (index.py: bad episodes skipped and counted, images never decoded) and takes the
q01/q99 of the labeler's input signal on the way. ``SampleLoader`` (records.py) does the
per-record work. Bad records found at load time (undecodable image, prompt longer than ``seq_len``) come out as
``Skipped`` markers; ``FoldSkips`` drops them *before* batching, so every batch is full and fixed-shape, and
forwards their counts with the next good record; ``ToBatch`` adds them to the iterator's ``SkipCounter`` in the
main process. A dropped record is simply not used, so the output depends only on the pipeline position and a
restored iterator continues exactly.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Mapping, Sequence
from typing import Any

import grain
import numpy as np

from motionvla_jax.batch import Batch
from motionvla_jax.data import errors, mixture, order, sharding, skips
from motionvla_jax.data.main_guard import MainGuardError, check_main_guard  # noqa: F401  (MainGuardError: re-exported)
from motionvla_jax.data.pipeline_config import PipelineConfig
from motionvla_jax.data.records import BackendTokenizer, DatasetPlan, SampleLoader, Skipped
from motionvla_jax.data.resolved import ResolvedDataset, resolve_datasets
from motionvla_jax.tokens import load_qwen_tokenizer

__all__ = ["PipelineConfig", "Pipeline", "PipelineIterator", "build_pipeline", "record_seed"]

logger = logging.getLogger(__name__)


class RunOfBadRecordsError(ValueError):
    """So many records in a row were skipped that the configuration, not the data, is the likely cause."""

    def __init__(self, total: int, counts: np.ndarray, last: Skipped):
        reasons = {skips.REASONS[r] for r in np.flatnonzero(counts.sum(axis=0))}
        if reasons == {"prompt_too_long"}:
            message = (f"{total} records in a row had a prompt longer than seq_len: {last.detail}; "
                       "raise seq_len (--seq-len)")
        else:
            message = (f"{total} records in a row were bad data ({', '.join(sorted(reasons))}; last: "
                       f"{last.detail or last.reason}); is a whole dataset broken?")
        super().__init__(message)


class FoldSkipsIterDataset(grain.IterDataset):
    """Drops ``Skipped`` markers before batching and attaches their dense counts to the next good record."""

    def __init__(self, parent: grain.IterDataset, num_datasets: int, max_consecutive: int = 1000):
        super().__init__(parent)
        self.num_datasets = num_datasets
        self.max_consecutive = max_consecutive

    def __iter__(self) -> grain.DatasetIterator:
        return _FoldSkipsIterator(self._parent.__iter__(), self.num_datasets, self.max_consecutive)


class _FoldSkipsIterator(grain.DatasetIterator):
    def __init__(self, parent: grain.DatasetIterator, num_datasets: int, max_consecutive: int):
        super().__init__(parent)
        self.num_datasets = num_datasets
        self.max_consecutive = max_consecutive

    def __next__(self) -> dict[str, np.ndarray]:
        counts = np.zeros((self.num_datasets, len(skips.REASONS)), np.int32)
        while True:
            try:
                element = next(self._parent)
            except StopIteration:
                if counts.any():  # bad records after the last good one have no record to travel with: log them
                    nonzero = {(d, skips.REASONS[r]): int(counts[d, r]) for d, r in zip(*np.nonzero(counts))}
                    logger.warning("end of data: %d more records skipped after the last batch "
                                   "(dataset index, reason: count): %s", int(counts.sum()), nonzero)
                raise
            if not isinstance(element, Skipped):
                return {**element, "skips": counts}
            counts[element.dataset_index, skips.REASON_INDEX[element.reason]] += 1
            if counts.sum() >= self.max_consecutive:
                raise RunOfBadRecordsError(int(counts.sum()), counts, element)

    # Markers carry no state: the parent's position is the whole state, so restores are exact.
    def get_state(self):
        return self._parent.get_state()

    def set_state(self, state):
        self._parent.set_state(state)


class ToBatchIterDataset(grain.IterDataset):
    """Batched record dicts -> ``Batch``; the skip counts go into the iterator's ``SkipCounter`` (and the logs)."""

    def __init__(self, parent: grain.IterDataset, datasets: Sequence[str], initial_skips: Mapping[str, int],
                 log_every_s: float, num_workers: int = 0, settings: Mapping[str, Any] | None = None):
        super().__init__(parent)
        self.datasets = tuple(datasets)
        self.initial_skips = dict(initial_skips)
        self.log_every_s = log_every_s
        self.num_workers = num_workers
        self.settings = dict(settings or {})

    def __iter__(self) -> PipelineIterator:
        counter = skips.SkipCounter(self.datasets, log_every_s=self.log_every_s)
        counter.load_state(self.initial_skips)
        return PipelineIterator(self._parent.__iter__(), counter, self.num_workers, self.settings)



class PipelineIterator(grain.DatasetIterator):
    """Yields ``Batch``es; ``get_state``/``set_state`` cover the data position and the skip counts."""

    def __init__(self, parent: grain.DatasetIterator, skip_counter: skips.SkipCounter, num_workers: int = 0,
                 settings: Mapping[str, Any] | None = None):
        super().__init__(parent)
        self.skips = skip_counter
        self.num_workers = num_workers
        self.settings = dict(settings or {})
        self._guard_checked = False

    def __next__(self) -> Batch:
        if self.num_workers > 0 and not self._guard_checked:  # the first next() starts the worker processes
            check_main_guard()
            self._guard_checked = True
        try:
            element = next(self._parent)
        except StopIteration:
            self.skips.log()
            raise
        self.skips.add_dense(element["skips"].sum(axis=0))
        self.skips.maybe_log()
        return Batch(images=element["image"], tokens=element["tokens"], lengths=element["length"],
                     loss_mask=element["loss_mask"], actions=element["action"], motion_codes=element["motion_code"],
                     dataset_index=element["dataset_index"], wrist_images=element.get("wrist_image"),
                     state=element.get("state"))

    def get_state(self) -> dict[str, Any]:
        data = self._parent.get_state()
        try:
            position = records_consumed(data)
        except IteratorStateError:  # at the end of the data with workers: restorable only as it is
            position = None
        return {"data": data, "skips": self.skips.to_state(), "num_workers": self.num_workers,
                "position": position, "settings": self.settings}

    def set_state(self, state: Mapping[str, Any]) -> None:
        """Restores a saved position; a state saved with another worker count is converted (the record order
        does not depend on it), and a state that is not this pipeline's is refused with what differs."""
        if not isinstance(state, Mapping) or "data" not in state or "skips" not in state:
            raise IteratorStateError(f"not a data pipeline iterator state (keys: "
                                     f"{sorted(state) if isinstance(state, Mapping) else type(state).__name__})")
        saved_settings = state.get("settings")
        if saved_settings is not None:
            differ = [f"{key}: saved {saved_settings.get(key)!r}, now {value!r}" for key, value in self.settings.items()
                      if _jsonish(saved_settings.get(key)) != _jsonish(value)]
            if differ:
                raise IteratorStateError("the saved iterator state is from a pipeline with another record order ("
                                         + "; ".join(differ) + "); resuming would silently change the data")
        data = state["data"]
        saved_workers = state.get("num_workers")
        if saved_workers is None:  # written before worker counts were recorded: batches were built per worker
            saved_workers = _workers_of(data)
            if saved_workers != 0 or self.num_workers != 0:
                raise IteratorStateError(f"the saved iterator state has no worker count (an older layout, saved "
                                         f"with {saved_workers} workers) and cannot be restored into "
                                         f"num_workers={self.num_workers}; restart the data from the beginning")
        if saved_workers != self.num_workers:
            position = records_consumed(data)
            logger.info("data pipeline: converting an iterator state saved with num_workers=%s to num_workers=%d "
                        "(position %d records)", saved_workers, self.num_workers, position)
            data = state_at(position, self.num_workers)
        try:
            self._parent.set_state(data)
        except (KeyError, TypeError, IndexError) as err:
            raise IteratorStateError(f"the saved iterator state does not fit this pipeline (num_workers="
                                     f"{self.num_workers}, saved with {saved_workers}): {type(err).__name__}: "
                                     f"{err}") from None
        self.skips.load_state(state["skips"])

    def close(self) -> None:
        self.skips.log()
        super().close()


class IteratorStateError(ValueError):
    """A saved iterator state that cannot be restored into this pipeline; the message says what differs."""


def order_settings(config: PipelineConfig, process_index: int | None, process_count: int | None) -> dict[str, Any]:
    """The settings that decide which record sits at each position (saved with the iterator state and compared on
    restore; worker count, batch size and threads do not change the record stream)."""
    import jax

    return {"datasets": list(config.datasets), "weights": list(config.weights) if config.weights else None,
            "balance_by_size": config.balance_by_size, "split": config.split, "seed": config.seed,
            "shuffle": config.shuffle, "shuffle_block_episodes": config.shuffle_block_episodes,
            "shuffle_frames": config.shuffle_frames,
            "num_epochs": config.num_epochs,
            "process_index": jax.process_index() if process_index is None else int(process_index),
            "process_count": jax.process_count() if process_count is None else int(process_count)}


def _jsonish(value):
    """Tuples and lists compare equal (a state that went through JSON comes back with lists)."""
    if isinstance(value, (list, tuple)):
        return [_jsonish(v) for v in value]
    return value


def _workers_of(data: Mapping[str, Any]) -> int | None:
    """The worker count a grain state was saved with: 0 for a plain reader, the interleave width otherwise."""
    if isinstance(data, Mapping) and "next_index" in data:
        return 0
    if isinstance(data, Mapping) and "iterators_in_use_states" in data:
        return len(data["iterators_in_use_states"])
    return None


def records_consumed(data: Mapping[str, Any]) -> int:
    """How many records (good or skipped) of the mixture a saved grain state has consumed, for any worker count.

    0 workers: ``{"next_index": N}``. W workers: grain's interleave over W readers of the positions k, k+W, ...,
    each with its own ``next_index``; the sum is N.
    """
    workers = _workers_of(data)
    try:
        if workers == 0:
            return int(data["next_index"])
        if workers:
            if any(data.get("exhausted", [])) or data.get("future_states"):
                raise IteratorStateError("the saved iterator state is at the end of the data or mid-restart; "
                                         "restore it with the worker count it was saved with "
                                         f"(num_workers={workers})")
            return sum(int(s["next_index"]) for s in data["iterators_in_use_states"])
    except (KeyError, TypeError) as err:
        raise IteratorStateError(f"unreadable iterator state ({type(err).__name__}: {err})") from None
    keys = sorted(data) if isinstance(data, Mapping) else type(data).__name__
    raise IteratorStateError(f"not a data pipeline iterator state (keys: {keys})")


def state_at(position: int, num_workers: int) -> dict[str, Any]:
    """The grain state of a pipeline with ``num_workers`` workers that has consumed ``position`` records."""
    if num_workers == 0:
        return {"next_index": position}
    return {"next_index_in_cycle": position % num_workers, "next_index_in_datasets": num_workers,
            "iterators_in_use_indices": list(range(num_workers)),
            "iterators_in_use_states": [{"next_index": (position - k + num_workers - 1) // num_workers}
                                        for k in range(num_workers)],
            "exhausted": [0] * num_workers, "future_states": {}}


@dataclasses.dataclass(frozen=True)
class Pipeline:
    """A built pipeline: ``iter(pipeline)`` gives a fresh ``PipelineIterator`` at the start of the data."""

    config: PipelineConfig
    plans: tuple[DatasetPlan, ...]
    probabilities: np.ndarray  # sampling probability per plan
    skips: skips.SkipCounter  # what indexing left out
    dataset: grain.IterDataset
    loader: SampleLoader
    rows: grain.MapDataset  # this process's (dataset, episode, step) rows in reading order, before any skip
    resolved: tuple[ResolvedDataset, ...] = ()  # per dataset: spec, source, statistics, labeler (resolved.py)

    @property
    def datasets(self) -> tuple[str, ...]:
        return tuple(plan.name for plan in self.plans)

    @property
    def statistics(self) -> dict[str, Mapping[str, Any]]:
        """``{dataset: {"action": ...}}`` in the dataset_statistics.json shape, to save with a checkpoint (with
        ``"state"`` too when the pipeline feeds the proprio state: the policy normalizes its input with it)."""
        return {plan.name: {"action": dict(plan.action_statistics)}
                | ({"state": dict(plan.state_statistics)} if plan.state_statistics is not None else {})
                for plan in self.plans}

    def __iter__(self) -> PipelineIterator:
        return iter(self.dataset)


def build_pipeline(
    config: PipelineConfig,
    *,
    sources: Mapping[str, Sequence] | None = None,
    process_index: int | None = None,
    process_count: int | None = None,
) -> Pipeline:
    """Indexes the datasets, builds the grain graph and returns the ``Pipeline``.

    ``sources`` maps dataset name -> a sequence of ``StandardEpisode`` (default: opened from ``config.data_dir``);
    it must be picklable when ``num_workers > 0``. Unknown dataset names are skipped and counted (``strict``:
    raised). ``process_index/count`` default to jax's; each process reads a disjoint shard.
    """
    counter = skips.SkipCounter(config.datasets, log_every_s=config.log_every_s)
    resolved = resolve_datasets(config, counter, sources)  # each dataset looked up once, here, and handed down
    names = [r.name for r in resolved]
    opened = [r.source for r in resolved]
    plans = tuple(r.plan for r in resolved)
    if config.state:  # one state token width for the whole mixture
        widths = {p.name: len(p.state_statistics["q01"]) for p in plans}
        if len(set(widths.values())) > 1:
            raise errors.UnknownInputError(f"PipelineConfig.state: the datasets' proprio vectors have different "
                                           f"lengths {widths}; mix datasets with one state layout")
    weights = config.weights or (1.0,) * len(config.datasets)
    kept_weights = [weights[config.datasets.index(name)] for name in names]
    probabilities = mixture.mixture_weights(kept_weights, [len(p.index) for p in plans],
                                            balance=config.balance_by_size)
    counter.log()

    if config.shuffle_frames is not None:
        means = [len(p.index) / max(int(np.count_nonzero(p.index.episode_lengths)), 1) for p in plans]
        blocks = order.budget_blocks(config.shuffle_frames, probabilities, means)
        if config.episode_cache is None:
            config = dataclasses.replace(config, episode_cache=order.budget_cache(blocks))
        logger.info("shuffle budget %d frames: blocks of %s episodes, episode cache %d", config.shuffle_frames,
                    dict(zip(names, blocks)), config.cache_episodes)
    else:
        blocks = [config.shuffle_block_episodes] * len(plans)
    per_dataset = []
    for i, plan in enumerate(plans):
        rows = np.concatenate([np.full((len(plan.index), 1), i, np.int32), plan.index.rows], axis=1)
        if not config.shuffle:
            ds = grain.MapDataset.source(rows)
        elif blocks[i] is None:
            ds = grain.MapDataset.source(rows).shuffle(seed=_derived_seed(config.seed, i))
        else:
            ds = order.BlockShuffleMapDataset(rows, plan.index.episode_lengths, blocks[i],
                                              _derived_seed(config.seed, i))
        per_dataset.append(ds.repeat(config.num_epochs))
    tokenizer = BackendTokenizer.from_hf(load_qwen_tokenizer(config.tokenizer_path))
    loader = SampleLoader(config, plans, opened, tokenizer)
    mixed = mixture.mix(per_dataset, probabilities)
    rows = sharding.process_shard(mixed, process_index, process_count)
    # The record RNG is keyed by the position in the whole mixture, so shards never share augmentation draws.
    ds = mixed.random_map(loader, seed=record_seed(config.seed, len(plans)))
    ds = sharding.process_shard(ds, process_index, process_count)
    it = ds.to_iter_dataset(grain.ReadOptions(num_threads=config.read_threads, prefetch_buffer_size=config.prefetch))
    if config.num_workers > 0:
        # Workers compute records (worker k: positions k, k+W, ...) and grain interleaves them back round-robin,
        # so the record stream, and with skips folded and batches built here, every batch, is the same for any
        # worker count. Batching inside the workers would make batch b hold positions b*B*W + k + W*i instead.
        it = it.mp_prefetch(grain.MultiprocessingOptions(num_workers=config.num_workers,
                                                         per_worker_buffer_size=config.prefetch * config.batch_size))
    it = FoldSkipsIterDataset(it, len(plans))
    it = it.batch(config.batch_size, drop_remainder=True)
    it = ToBatchIterDataset(it, [p.name for p in plans], counter.to_state(), config.log_every_s,
                            config.num_workers, order_settings(config, process_index, process_count))
    return Pipeline(config=config, plans=plans, probabilities=probabilities, skips=counter, dataset=it,
                    loader=loader, rows=rows, resolved=resolved)


def _derived_seed(seed: int, stream: int) -> int:
    """Independent 32-bit seeds for the per-dataset shuffles and the record RNG, from one config seed."""
    return int(np.random.SeedSequence([seed, stream]).generate_state(1, dtype=np.uint32)[0])


def record_seed(seed: int, num_datasets: int) -> int:
    """Seed of the record RNG pool (after the ``num_datasets`` shuffle seeds): a record at mixture position i
    draws from ``grain.experimental.RngPool(record_seed).acquire_rng(i)``."""
    return _derived_seed(seed, num_datasets)
