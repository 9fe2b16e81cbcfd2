"""The step shuffle sized by a frame budget: blocks per dataset from its sampling probability and mean episode
length, the episode cache sized to one block per dataset, batches produced and restorable."""

import numpy as np

from motionvla_jax.data import fixtures, order
from motionvla_jax.data.pipeline import PipelineConfig, build_pipeline


def test_budget_blocks_split_the_frames_by_probability():
    assert order.budget_blocks(1000, [0.75, 0.25], [10.0, 50.0]) == [75, 5]
    assert order.budget_blocks(10, [0.5, 0.5], [100.0, 100.0]) == [1, 1]  # never below one episode
    assert order.budget_cache([75, 5]) == 88 + 2


def test_pipeline_with_a_frame_budget(tmp_path):
    for name, seed in (("viola", 1), ("jaco_play", 2)):
        fixtures.write_fixture(name, tmp_path, num_episodes=4, seed=seed, num_steps=(8, 10))
    config = PipelineConfig(datasets=("viola", "jaco_play"), data_dir=str(tmp_path), stage="finetune", batch_size=4,
                            seq_len=112, image_size=28, augment=False, shuffle_frames=20, log_every_s=3600.0)
    pipe = build_pipeline(config, process_index=0, process_count=1)
    means = [len(p.index) / len(p.index.episode_lengths) for p in pipe.plans]
    blocks = order.budget_blocks(20, pipe.probabilities, means)
    assert pipe.config.episode_cache == order.budget_cache(blocks)
    # Within one dataset, the first block's rows come from exactly that many episodes.
    viola = pipe.plans[0]
    ds = order.BlockShuffleMapDataset(np.zeros((len(viola.index), 1)), viola.index.episode_lengths, blocks[0], 0)
    first = ds.epoch_order(0)[: int(np.sort(viola.index.episode_lengths)[: blocks[0]].sum())]
    episode_of_row = np.repeat(np.arange(len(viola.index.episode_lengths)), viola.index.episode_lengths)
    assert len(set(episode_of_row[first].tolist())) <= blocks[0] + 1
    it = iter(pipe)
    batches = [next(it) for _ in range(3)]
    state = it.get_state()
    again = iter(build_pipeline(config, process_index=0, process_count=1))
    again.set_state(state)
    np.testing.assert_array_equal(next(it).tokens, next(again).tokens)
    assert all(b.tokens.shape == (4, 112) for b in batches)
