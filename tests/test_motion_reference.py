"""The vectorized labelers equal their plain per-step references (motionvla_jax/motion/reference.py).

Pose values are multiples of 1/8 and the statistics span a power of two, so every window sum is exact in
floating point and both implementations see bit-identical numbers: equality must then be exact.
"""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from motionvla_jax.motion import AdaptiveConfig, FixedConfig, label, label_batch
from motionvla_jax.motion.adaptive import CHUNK_STEPS, adaptive_plan
from motionvla_jax.motion.reference import adaptive_reference, fixed_reference


@st.composite
def episodes(draw, max_steps=40):
    steps = draw(st.integers(1, max_steps))
    kind = draw(st.sampled_from(["noise", "segments"]))
    rng = np.random.default_rng(draw(st.integers(0, 2**31)))
    if kind == "noise":
        pose = rng.integers(-8, 9, size=(steps, 6))
    else:  # piecewise constant runs with exact zeros in between, the case the window logic cares about
        pose = np.repeat(rng.integers(-8, 9, size=(steps, 6)) * (rng.random((steps, 6)) < 0.5), 1, axis=0)
        run = rng.integers(1, 6, size=steps)
        pose = np.repeat(pose, run, axis=0)[:steps]
    grip = rng.choice([0.0, 0.5, 1.0], size=steps)
    actions = np.concatenate([pose / 8.0, grip[:, None]], axis=1)
    return actions


@st.composite
def adaptive_configs(draw):
    f = draw(st.sampled_from([0.1, 0.2, 0.3]))
    m = f + draw(st.sampled_from([0.0, 0.2, 0.5]))
    s = m + draw(st.sampled_from([0.0, 0.5, 1.0]))
    return AdaptiveConfig(
        fast_s=f, mid_s=m, slow_s=s, tau_s=draw(st.sampled_from([0.1, 0.5, 1.0])),
        gripper_s=draw(st.sampled_from([0.1, 0.4])),
        move_threshold=draw(st.sampled_from([0.02, 0.1, 0.3])), angle_threshold=draw(st.sampled_from([0.05, 0.2])),
        axis_thresholds=(draw(st.sampled_from([0.0, 0.05])),) * 3 + (draw(st.sampled_from([0.0, 0.05])),) * 3,
        beta=draw(st.sampled_from([0.0, 0.1, 0.5])), axis_share=draw(st.sampled_from([0.3, 0.6])),
        gripper_threshold=draw(st.sampled_from([0.25, 0.5])), smooth_s=draw(st.sampled_from([0.0, 0.1, 0.35, 1.0])),
        extend=draw(st.booleans()), gripper_behind_s=draw(st.sampled_from([0.0, 0.2, 0.5])),
        gap_s=draw(st.sampled_from([0.0, 0.1, 0.3])), delay_s=draw(st.sampled_from([0.0, 0.1, 0.4])),
        continue_last=draw(st.booleans()),
        move_floor=draw(st.sampled_from([None, 0.0, 0.5, 4.0])), angle_floor=draw(st.sampled_from([None, 1.0])),
        direction=draw(st.sampled_from(["forward", "backward"])),
        normalization=draw(st.sampled_from(["group", "scale", "affine"])), clip=draw(st.sampled_from([0.5, 1.0])),
        drift_s=draw(st.sampled_from([0.0, m, m + 0.3, m + 1.0])), drift_share=draw(st.sampled_from([0.1, 0.35, 1.0])),
        drift_straight=draw(st.sampled_from([0.0, 0.5, 0.9])), drift_steady=draw(st.sampled_from([0.0, 0.25, 0.6])),
        min_segment_s=draw(st.sampled_from([0.0, 0.2, 0.35, 0.8])), stroke_words=draw(st.booleans()),
        rotation_config=draw(st.sampled_from([None, AdaptiveConfig(), AdaptiveConfig(gap_s=0.0, min_segment_s=0.3)])))


FPS = st.sampled_from([3.0, 5.0, 10.0, 15.0, 30.0])
# q01 / q99 with a power-of-two span: normalization multiplies by a power of two and stays exact.
STATS = st.tuples(st.integers(-4, 0), st.integers(-2, 1)).map(
    lambda a: (np.full(7, a[0] / 4.0), np.full(7, a[0] / 4.0 + 2.0 ** a[1])))


@settings(max_examples=120, deadline=None)
@given(episodes(), FPS, STATS, adaptive_configs())
def test_adaptive_equals_reference(actions, fps, stats, config):
    q01, q99 = stats
    got = label(actions, fps, q01, q99, config=config)
    want = adaptive_reference(actions, fps, q01, q99, config)
    np.testing.assert_array_equal(got, want)


@settings(max_examples=120, deadline=None)
@given(episodes(), st.sampled_from([0.125, 0.25, 0.5]), st.integers(1, 5), st.sampled_from([1.0, 2.0, 3.0]),
       st.sampled_from([1.0, 10.0]), st.sampled_from([None, 0.25]), st.booleans())
def test_fixed_equals_reference(actions, theta, lookahead, cap, divisor, grip, repeat_last):
    config = FixedConfig(threshold=theta, lookahead=lookahead, l1_cap=cap, angle_divisor=divisor,
                         gripper_threshold=grip, repeat_last=repeat_last)
    np.testing.assert_array_equal(label(actions, 10.0, method="fixed", config=config),
                                  fixed_reference(actions, config))


@settings(max_examples=30, deadline=None)
@given(st.lists(episodes(max_steps=25), min_size=1, max_size=5), FPS, adaptive_configs())
def test_batch_equals_episode_by_episode(eps, fps, config):
    lengths = np.array([len(e) for e in eps])
    batch = np.full((len(eps), lengths.max() + 3, 7), 7.0)  # padding garbage must not leak into labels
    for i, e in enumerate(eps):
        batch[i, :len(e)] = e
    q01, q99 = np.full(7, -1.0), np.full(7, 1.0)
    for method, cfg in (("adaptive", config), ("fixed", FixedConfig(threshold=0.25))):
        got = label_batch(batch, lengths, fps, q01, q99, method=method, config=cfg)
        for i, e in enumerate(eps):
            np.testing.assert_array_equal(got[i, :len(e)], label(e, fps, q01, q99, method=method, config=cfg))
            assert not got[i, len(e):].any()


def test_batches_of_many_chunks_equal_episode_by_episode():
    # Enough long episodes that the labeler splits the batch into several chunks; NaN padding must not leak.
    rng = np.random.default_rng(0)
    lengths = rng.integers(1, 300, size=60)
    lengths[0] = 300
    batch = np.full((60, 300, 7), np.nan)
    for i, n in enumerate(lengths):
        batch[i, :n, :6] = rng.normal(0.0, 0.3, size=(n, 6)) * (rng.random((n, 1)) < 0.7)
        batch[i, :n, 6] = rng.random(n) < 0.5
    plan = adaptive_plan(AdaptiveConfig(), 20.0, np.full(7, -1.0), np.full(7, 1.0))
    assert -(-60 // (CHUNK_STEPS // (300 + plan.pad))) >= 3  # at least three chunks
    for config in (AdaptiveConfig(), AdaptiveConfig(direction="backward")):
        got = label_batch(batch, lengths, 20.0, np.full(7, -1.0), np.full(7, 1.0), config=config)
        for i, n in enumerate(lengths):
            np.testing.assert_array_equal(got[i, :n], label(batch[i, :n], 20.0, np.full(7, -1.0), np.full(7, 1.0),
                                                            config=config))
            assert not got[i, n:].any()
