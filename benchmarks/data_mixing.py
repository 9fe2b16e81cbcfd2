"""How well batches mix: distinct episodes per batch under the paper's settings, ours against OpenVLA's buffer.

    .venv/bin/python benchmarks/data_mixing.py [--batches 20] [--seed 0]

A batch drawn from few episodes is a batch of near-duplicate frames. OpenVLA reads trajectories in a shuffled order,
flattens them into frames and draws from a shuffle buffer of 256k frames (its config comment: 100k for Bridge, 1M
for OXE). This pipeline shuffles episodes globally and steps within blocks (``data/order.py``), so that every step of
an episode comes from one read of it; ``shuffle_frames`` sizes the blocks by a frame budget (block episodes =
budget x the dataset's sampling probability / its mean episode length; the episode cache holds one block per
dataset and 10% more, ``order.budget_blocks``) instead of a fixed episode count (two blocks of 32 cached). Here both reading orders are run on the
index only (no images), at the paper's batch sizes, over episode counts and mean lengths close to the releases
(approximate: they set the scale, the comparison does not depend on the exact values). Printed: mean distinct
episodes per global batch and the frames a process keeps resident for it, ours / baseline.
"""

from __future__ import annotations

import argparse

import numpy as np

from motionvla_jax.data.mixture import mixture_weights
from motionvla_jax.data.order import block_shuffle_order, budget_blocks

# (episodes, mean steps) of the releases, approximately.
OXE7 = {"furniture_bench": (5100, 800), "jaco_play": (976, 72), "taco_play": (3242, 62), "viola": (135, 570),
        "berkeley_autolab_ur5": (896, 110), "stanford_hydra": (550, 650), "austin_sailor": (240, 1400)}
LIBERO_SPATIAL = {"libero_spatial": (432, 120)}
SETTINGS = (("stage 1: oxe7, batch 2048", OXE7, 2048), ("stage 2: libero_spatial, batch 512", LIBERO_SPATIAL, 512))


def _lengths(episodes: int, mean: int, rng: np.random.Generator) -> np.ndarray:
    return np.maximum(2, rng.poisson(mean, episodes)).astype(np.int64)


def ours(datasets, batch, batches, frames, rng):
    """Distinct (dataset, episode) per batch, and the frames of the blocks a reader holds (two per dataset)."""
    lengths = {name: _lengths(e, m, rng) for name, (e, m) in datasets.items()}
    names = list(datasets)
    probs = mixture_weights([1.0] * len(names), [int(lengths[n].sum()) for n in names])
    streams, resident = {}, 0
    # The pipeline's own sizing (PipelineConfig.shuffle_frames): about one block per dataset resident, 10% more
    # cached; the fixed default keeps two blocks of 32 episodes per dataset.
    blocks = budget_blocks(frames, probs, [lengths[n].mean() for n in names]) if frames else [32] * len(names)
    for name, block in zip(names, blocks):
        order = block_shuffle_order(lengths[name], block, rng)
        episode_of_row = np.repeat(np.arange(len(lengths[name])), lengths[name])
        streams[name] = episode_of_row[order]
        resident += int((1.1 if frames else 2) * block * lengths[name].mean())
    picks = rng.choice(len(names), size=batch * batches, p=probs)
    position = dict.fromkeys(names, 0)
    distinct = []
    for b in range(batches):
        seen = set()
        for d in picks[b * batch:(b + 1) * batch]:
            name = names[d]
            seen.add((d, int(streams[name][position[name] % len(streams[name])])))
            position[name] += 1
        distinct.append(len(seen))
    return float(np.mean(distinct)), resident


def openvla_buffer(datasets, batch, batches, buffer, rng):
    """OpenVLA's order: trajectories interleaved per dataset, frames mixed by weight, a shuffle buffer of ``buffer``."""
    lengths = {name: _lengths(e, m, rng) for name, (e, m) in datasets.items()}
    names = list(datasets)
    probs = mixture_weights([1.0] * len(names), [int(lengths[n].sum()) for n in names])
    flat = {}
    for name in names:
        episodes = rng.permutation(len(lengths[name]))
        flat[name] = np.repeat(episodes, lengths[name][episodes])
    position = dict.fromkeys(names, 0)

    def draw():
        d = int(rng.choice(len(names), p=probs))
        name = names[d]
        value = (d, int(flat[name][position[name] % len(flat[name])]))
        position[name] += 1
        return value

    pool = [draw() for _ in range(buffer)]
    distinct = []
    for _ in range(batches):
        seen = set()
        for _ in range(batch):
            i = int(rng.integers(buffer))
            seen.add(pool[i])
            pool[i] = draw()
        distinct.append(len(seen))
    return float(np.mean(distinct)), buffer


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--frames", type=int, default=256_000, help="our frame budget (frames a reader holds)")
    parser.add_argument("--buffer", type=int, default=256_000, help="OpenVLA's shuffle buffer (frames)")
    args = parser.parse_args()
    for title, datasets, batch in SETTINGS:
        rng = np.random.default_rng(args.seed)
        fixed, fixed_mem = ours(datasets, batch, args.batches, None, rng)
        budget, budget_mem = ours(datasets, batch, args.batches, args.frames, rng)
        base, base_mem = openvla_buffer(datasets, batch, args.batches, args.buffer, rng)
        print(f"{title}:")
        print(f"  blocks of 32 episodes:        {fixed:7.1f} distinct episodes per batch, {fixed_mem:>9,} frames held")
        print(f"  budget of {args.frames:,} frames: {budget:7.1f} distinct episodes per batch, "
              f"{budget_mem:>9,} frames held")
        print(f"  OpenVLA buffer {args.buffer:,}:   {base:7.1f} distinct episodes per batch, {base_mem:>9,} frames held")
        print(f"  ratio (frame budget / OpenVLA): {budget / base:.2f}x distinct episodes")


if __name__ == "__main__":
    main()
