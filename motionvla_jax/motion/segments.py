"""Runs of identical codes ("segments") and the label statistics built on them."""

from __future__ import annotations

from collections import Counter

import numpy as np

from motionvla_jax.motion.text import codes_to_texts


def segment_bounds(codes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start and end (exclusive) indices of the maximal runs of identical rows of codes [T, 6]."""
    codes = np.asarray(codes)
    if len(codes) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    change = np.flatnonzero(np.any(codes[1:] != codes[:-1], axis=-1)) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [len(codes)]])
    return starts, ends


def step_accuracy(pred: np.ndarray, true: np.ndarray, lengths: np.ndarray) -> float:
    """Share of real steps whose whole predicted code equals the true code; codes are [B, T, 6]."""
    valid = np.arange(pred.shape[1])[None, :] < lengths[:, None]
    return float(np.all(pred == true, axis=-1)[valid].mean())


def false_segments(pred: np.ndarray, true: np.ndarray) -> tuple[int, int]:
    """(false, total) predicted segments of one episode: false when under half its steps carry its code."""
    starts, ends = segment_bounds(pred)
    match = np.all(pred == true, axis=-1).astype(np.int64)
    hits = np.add.reduceat(match, starts) if len(starts) else np.zeros(0)
    return int(np.sum(2 * hits < ends - starts)), int(len(starts))


def label_summary(texts_per_episode: list[list[str]]) -> dict:
    """Label histogram, segments per episode and mean segment length (steps) of labelled episodes."""
    histogram: Counter[str] = Counter()
    segments, lengths = [], []
    for texts in texts_per_episode:
        histogram.update(texts)
        runs = 1 + sum(1 for a, b in zip(texts, texts[1:]) if a != b) if texts else 0
        segments.append(runs)
        lengths.append(len(texts))
    total_segments = sum(segments)
    return {
        "episodes": len(texts_per_episode),
        "steps": sum(lengths),
        "histogram": dict(histogram.most_common()),
        "segments_per_episode": segments,
        "mean_segment_length": (sum(lengths) / total_segments) if total_segments else 0.0,
    }


def summary_of_codes(codes_per_episode: list[np.ndarray]) -> dict:
    """`label_summary` of code arrays [T, 6]."""
    return label_summary([codes_to_texts(c) for c in codes_per_episode])
