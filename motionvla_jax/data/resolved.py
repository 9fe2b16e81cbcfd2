"""Each dataset of a run resolved once: its spec, source, statistics and labeler, looked up at the top of the
pipeline and handed down, so nothing below looks a name up again.

``resolve_datasets`` is the one place a run's dataset names meet the registry (``registry.get``), the readers
(``sources.open_dataset``), the step index (index.py, with the labeler input's q01/q99 taken on the way) and the
statistics (``stats.dataset_statistics``, or a ``statistics_path`` file); the records are built from each
``ResolvedDataset.plan``. Unknown names are skipped and counted (``strict``: raised).
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from motionvla_jax import motion
from motionvla_jax.data import errors, index, index_cache, registry, skips, sources, stats
from motionvla_jax.data.episode import StandardEpisode
from motionvla_jax.data.pipeline_config import MotionLabeler, PipelineConfig
from motionvla_jax.data.records import DatasetPlan, motion_signal, motion_signal_code
from motionvla_jax.data.spec import DatasetSpec

logger = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class ResolvedDataset:
    """One dataset of the mixture, resolved: what every stage below needs of it, by reference."""

    name: str
    spec: DatasetSpec
    source: Sequence[StandardEpisode]  # the split the pipeline reads
    statistics: Mapping[str, Any]  # the dataset_statistics.json entry: "action" (and "state" with config.state)
    labeler: MotionLabeler
    plan: DatasetPlan  # the step index and the numbers the records need (motion signal and its q01/q99)


def resolve_datasets(config: PipelineConfig, counter: skips.SkipCounter,
                     given: Mapping[str, Sequence] | None = None) -> tuple[ResolvedDataset, ...]:
    """The known datasets of ``config`` in mixture order, each looked up, opened, indexed and given its statistics
    once; ``given`` replaces the opened sources (name -> sequence of ``StandardEpisode``)."""
    specs = []
    for name in config.datasets:
        try:
            specs.append(registry.get(name, config.data_dir))
        except errors.UnknownDatasetError:
            if config.strict:
                raise
            counter.add(name, "unknown_dataset")
            logger.warning("data pipeline: unknown dataset %r left out of the mixture", name)
    if not specs:
        raise errors.UnknownDatasetError(f"none of the datasets {config.datasets} is registered")
    for spec in specs:
        if config.wrist_camera:
            spec.require_key("wrist_image_key")
        if config.state:
            spec.require_key("proprio_key")
    opened = [given[spec.name] if given is not None else
              sources.open_dataset(spec, config.data_dir, config.split, wrist=config.wrist_camera) for spec in specs]
    out = []
    for spec, source in zip(specs, opened):
        labeler = config.labeler_for(spec.name)
        signal = spec.motion_signal if labeler.signal == "auto" else labeler.signal
        built, q01, q99 = _index(config, spec.name, source, signal, counter)
        statistics = _statistics(config, spec)
        plan = DatasetPlan(name=spec.name, fps=float(spec.fps), index=built, action_statistics=statistics["action"],
                           motion_q01=np.asarray(q01, np.float32), motion_q99=np.asarray(q99, np.float32),
                           motion_signal=signal, labeler=labeler, state_statistics=_state_statistics(config, spec,
                                                                                                     statistics))
        out.append(ResolvedDataset(name=spec.name, spec=spec, source=source, statistics=statistics, labeler=labeler,
                                   plan=plan))
    return tuple(out)


def _statistics(config: PipelineConfig, spec: DatasetSpec) -> Mapping[str, Any]:
    """The statistics entry of one dataset: from ``config.statistics_path``, else computed (and cached)."""
    name = spec.name
    if config.statistics_path is not None:
        table = stats.load_dataset_statistics(config.statistics_path)
        if name not in table:
            raise KeyError(f"{config.statistics_path}: no statistics for dataset {name!r} (has {sorted(table)})")
        entry = table[name]
        if config.state and not isinstance(entry.get("state"), Mapping):
            raise errors.UnknownInputError(f"{config.statistics_path}: dataset {name!r} has no 'state' statistics "
                                           "(the raw proprio vector's q01/q99; recompute with `motionvla data stats`)")
        return entry
    return stats.dataset_statistics(spec, config.data_dir, skip_bad_episodes=not config.strict)


def _index(config: PipelineConfig, name: str, source: Sequence, signal: str,
           counter: skips.SkipCounter) -> tuple[index.StepIndex, Any, Any]:
    """One dataset's step index (bad episodes skipped and counted; cached on disk for registry sources) and the
    labeler input's q01/q99, taken on the way."""
    cache = index_cache.cache_file(source, config.split, motion_signal_code(signal))  # holds the signal's q01/q99
    cached = index_cache.load(cache)
    if cached is not None and not (config.strict and cached[1]):  # strict: re-read to raise the real error
        lengths, skipped, q01, q99 = cached
        logger.info("index of %s: %d episodes from %s", name, len(lengths), cache)
        for reason, count in skipped.items():
            counter.add(name, reason, count)
        built = index.StepIndex(dataset=name, rows=index.rows_from_lengths(lengths), episode_lengths=lengths)
    else:
        signals = []

        def load(episode: int) -> StandardEpisode:
            loaded = source[episode]
            signals.append(motion_signal(loaded, signal))  # the labeler's input, for its q01/q99
            return loaded

        before = {r: counter.get(name, r) for r in skips.REASONS}
        built = index.build_index(name, len(source), load, skips=counter, strict=config.strict)
        q01, q99 = motion.action_stats(np.concatenate(signals)) if signals else (None, None)
        if signals:
            skipped = {r: counter.get(name, r) - before[r] for r in skips.REASONS if counter.get(name, r) > before[r]}
            index_cache.save(cache, built.episode_lengths, skipped, q01, q99)
    if len(built) == 0:
        raise ValueError(f"dataset {name!r} under {config.data_dir}: no usable steps in split {config.split!r} "
                         f"({counter.total(name)} episodes skipped: {counter.summary()})")
    return built, q01, q99


def _state_statistics(config: PipelineConfig, spec: DatasetSpec, entry: Mapping[str, Any]) -> Mapping | None:
    """The raw proprio vector's statistics when the pipeline feeds the state token (a narrow dimension warned)."""
    if not config.state:
        return None
    if not isinstance(entry.get("state"), Mapping):
        raise errors.UnknownInputError(f"dataset {spec.name!r}: no statistics of its proprio vector "
                                       f"({spec.proprio_key!r}) were computed; is the key in every episode?")
    for line in stats.narrow_state_dimensions(entry["state"]):
        logger.warning("dataset %s: %s", spec.name, line)
    return entry["state"]
