"""The synthetic ground-truth generator, and the labelers' quality on it (a behaviour check, not a benchmark)."""

import numpy as np
import pytest

from motionvla_jax.motion import FixedConfig, action_stats, label_batch
from motionvla_jax.motion.segments import step_accuracy
from motionvla_jax.motion.synthetic import SYNTHETIC_TUNED, Condition, make_dataset, pad_episodes


def test_episodes_are_reproducible_and_consistent_with_their_truth():
    cond = Condition("clean", fps=10.0, num_episodes=3)
    a, b = make_dataset(cond, seed=5), make_dataset(cond, seed=5)
    for ea, eb in zip(a, b):
        np.testing.assert_array_equal(ea.actions, eb.actions)
    for e in a:
        assert e.actions.shape[1] == 7 and e.codes.shape == (len(e.actions), 6)
        still = ~np.any(e.codes[:, :5], axis=1)
        assert np.all(e.actions[still, :6] == 0)  # pauses and gripper events do not move without noise
        moving_axes = e.codes[:, :3] != 0
        assert np.all(np.sign(e.actions[:, :3][moving_axes]) == e.codes[:, :3][moving_axes])
        # A gripper segment ends where the command switches to the announced state.
        ends = np.flatnonzero((e.codes[:-1, 5] != 0) & (e.codes[1:, 5] == 0))
        for t in ends:
            assert e.actions[t + 1, 6] == (1.0 if e.codes[t, 5] > 0 else 0.0) != e.actions[t, 6]


def test_noise_levels_and_validation():
    quiet = make_dataset(Condition("q", noise=0.0, jitter=0.0, num_episodes=1), 1)[0]
    noisy = make_dataset(Condition("n", noise=0.05, jitter=0.5, num_episodes=1), 1)[0]
    assert np.count_nonzero(quiet.actions[:, :6]) < np.count_nonzero(noisy.actions[:, :6])
    with pytest.raises(ValueError, match="Condition 'bad': fps must be > 0"):
        Condition("bad", fps=0.0)


@pytest.mark.parametrize(("fps", "jittery_floor"), [(5.0, 0.45), (30.0, 0.7)])
def test_adaptive_labels_clean_and_jittery_data_well_where_ecot_default_fails(fps, jittery_floor):
    for jitter, noise, floor in ((0.0, 0.0, 0.85), (0.25, 0.02, jittery_floor)):
        cond = Condition("c", fps=fps, jitter=jitter, noise=noise, scale=1e-3, num_episodes=4)
        actions, truth, lengths = pad_episodes(make_dataset(cond, seed=3))
        q01, q99 = action_stats(np.concatenate([x[:n] for x, n in zip(actions, lengths)]))
        adaptive = step_accuracy(label_batch(actions, lengths, fps, q01, q99, config=SYNTHETIC_TUNED), truth,
                                 lengths)
        fixed = step_accuracy(label_batch(actions, lengths, fps, method="fixed", config=FixedConfig()), truth,
                              lengths)
        assert adaptive >= floor, (jitter, adaptive)
        assert fixed < 0.35  # ECoT's 0.03 threshold at a scale of 1e-3 sees (almost) nothing but "stop"
