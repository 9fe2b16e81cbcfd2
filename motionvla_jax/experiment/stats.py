"""Success over seeds x initial states: mean, spread, a 95% interval, and paired comparisons between arms.

An arm's outcome on one task is a 0/1 matrix ``[seeds, initial states]`` (every arm sees the same fixed initial
states, ``sim.evaluate``). Its success is the mean over both; the *spread* is the standard deviation of the
per-seed success over seeds (0 with one seed); the 95% interval is a two-way percentile bootstrap that resamples
seeds and initial states (per task, with replacement) together, so it widens with both seed-to-seed and
state-to-state variation. The average over tasks is the mean of the task means (the paper's Average column),
bootstrapped with the same seed draw for every task.

A *paired* comparison of arm A against arm B uses the same initial states: per state the success of A averaged
over its seeds minus that of B; the mean difference in points with a bootstrap interval that resamples the states
(jointly for A and B) and each arm's seeds; and the wins / losses / ties over states with a two-sided exact sign
test on the states where they differ. Pure functions of numpy arrays; a fixed ``seed`` makes every interval
reproducible.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

RESAMPLES = 2000


def success_matrix(runs: Mapping[int, Sequence[Mapping]], task: str) -> np.ndarray:
    """float [seeds, states] of one task from ``{seed: episodes}`` (episode dicts with task, init, success), states
    in one order for every seed (by their ``init`` label); a seed missing a state is an error naming it."""
    seeds = sorted(runs)
    rows, labels = [], None
    for seed in seeds:
        by_init = {e["init"]: float(e["success"]) for e in runs[seed] if e["task"] == task}
        if labels is None:
            labels = sorted(by_init)
        if sorted(by_init) != labels:
            raise ValueError(f"{task}: seed {seed} was evaluated on other initial states than seed {seeds[0]}")
        rows.append([by_init[label] for label in labels])
    return np.asarray(rows, np.float64).reshape(len(seeds), -1)


def _boot_means(mats: Sequence[np.ndarray], rng: np.random.Generator, resamples: int) -> np.ndarray:
    """[resamples] bootstrap means over tasks of the mean over resampled seeds x states."""
    n_seeds = mats[0].shape[0]
    seeds = rng.integers(0, n_seeds, (resamples, n_seeds))
    out = np.zeros(resamples)
    for m in mats:
        states = rng.integers(0, m.shape[1], (resamples, m.shape[1]))
        per_seed = m[seeds]  # [R, S, N]
        out += np.take_along_axis(per_seed, states[:, None, :].repeat(n_seeds, 1), axis=2).mean((1, 2))
    return out / len(mats)


def summarize(mats: Sequence[np.ndarray], *, seed: int = 0, resamples: int = RESAMPLES) -> dict:
    """``{"success", "spread", "ci95", "seeds", "episodes", "per_seed"}`` of one task (one matrix) or the average
    of several (one per task, the same seeds)."""
    mats = [np.asarray(m, np.float64) for m in mats]
    if not mats or any(m.ndim != 2 or m.shape[0] != mats[0].shape[0] or m.size == 0 for m in mats):
        raise ValueError("summarize needs one non-empty [seeds, states] matrix per task, the same seeds in each")
    per_seed = np.mean([m.mean(1) for m in mats], axis=0)  # [S]
    boot = _boot_means(mats, np.random.default_rng(seed), resamples)
    lo, hi = np.percentile(boot, [2.5, 97.5])
    return {"success": float(per_seed.mean()), "spread": float(per_seed.std(ddof=1)) if len(per_seed) > 1 else 0.0,
            "ci95": [float(lo), float(hi)], "seeds": int(mats[0].shape[0]),
            "episodes": int(sum(m.size for m in mats)), "per_seed": [float(v) for v in per_seed]}


def sign_test(wins: int, losses: int) -> float:
    """Two-sided exact binomial p-value of ``wins`` against ``losses`` under p = 1/2 (1.0 when both are 0)."""
    n = wins + losses
    if n == 0:
        return 1.0
    k = min(wins, losses)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2 ** n
    return float(min(1.0, 2 * tail))


def paired(a: Sequence[np.ndarray], b: Sequence[np.ndarray], *, seed: int = 0, resamples: int = RESAMPLES) -> dict:
    """Arm A against arm B on the same states (one matrix per task each, the same states per task):
    ``{"delta", "ci95", "wins", "losses", "ties", "sign_test_p"}``, delta and interval in points."""
    a = [np.asarray(m, np.float64) for m in a]
    b = [np.asarray(m, np.float64) for m in b]
    if len(a) != len(b) or any(x.shape[1] != y.shape[1] for x, y in zip(a, b)):
        raise ValueError("paired comparison needs the same tasks and initial states for both arms")
    rng = np.random.default_rng(seed)
    boot = np.zeros(resamples)
    wins = losses = ties = 0
    for x, y in zip(a, b):
        n = x.shape[1]
        states = rng.integers(0, n, (resamples, n))
        sx = rng.integers(0, x.shape[0], (resamples, x.shape[0]))
        sy = rng.integers(0, y.shape[0], (resamples, y.shape[0]))
        mx = x[sx].mean(1)  # [R, N]: resampled seeds' mean per state
        my = y[sy].mean(1)
        boot += np.take_along_axis(mx - my, states, axis=1).mean(1)
        xa, ya = x.mean(0), y.mean(0)
        wins += int((xa > ya).sum())
        losses += int((xa < ya).sum())
        ties += int((xa == ya).sum())
    boot /= len(a)
    delta = float(np.mean([x.mean() - y.mean() for x, y in zip(a, b)]))
    lo, hi = np.percentile(boot, [2.5, 97.5])
    return {"delta": 100 * delta, "ci95": [100 * float(lo), 100 * float(hi)], "wins": wins, "losses": losses,
            "ties": ties, "sign_test_p": sign_test(wins, losses)}
