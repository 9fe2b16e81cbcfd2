"""Sliding-window helpers against loops over steps, and the segment statistics."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from motionvla_jax.motion.segments import false_segments, label_summary, segment_bounds, step_accuracy
from motionvla_jax.motion.windows import SlidingWindows, prefix_sums, shift_steps, window_edge, window_sums


def span(t, w, n, direction):
    return range(t, min(t + w, n)) if direction == "forward" else range(max(0, t - w + 1), t + 1)


@settings(max_examples=80, deadline=None)
@given(st.integers(1, 30), st.integers(1, 12), st.sampled_from(["forward", "backward"]), st.integers(0, 2**31))
def test_running_sum_helpers_equal_loops(steps, w, direction, seed):
    rng = np.random.default_rng(seed)
    x = rng.integers(-5, 6, size=(2, steps, 3)).astype(np.float64)
    lengths = np.array([steps, max(1, steps // 2)])
    sums = window_sums(prefix_sums(x), w, direction)
    edge = window_edge(x[..., 0], lengths, w, direction)
    for b in range(2):
        for t in range(steps):
            np.testing.assert_array_equal(sums[b, t], x[b, list(span(t, w, steps, direction))].sum(axis=0))
            far = min(t + w, lengths[b] - 1) if direction == "forward" else max(t - w, 0)
            assert edge[b, t] == x[b, far, 0]


@settings(max_examples=80, deadline=None)
@given(st.integers(1, 40), st.lists(st.integers(1, 40), min_size=1, max_size=4), st.integers(0, 3),
       st.integers(0, 2**31))
def test_sliding_windows_equal_loops_for_every_op(steps, widths, shift, seed):
    rng = np.random.default_rng(seed)
    values = rng.integers(-5, 6, size=(3, steps))
    cases = [(values.astype(np.float32), np.add, np.sum), (values.astype(np.int16), np.maximum, np.max),
             (values.astype(np.int32), np.minimum, np.min), (values > 0, np.logical_and, np.all)]
    for x, op, reduce in cases:
        windows = SlidingWindows(x, op)
        for w in widths:  # several lengths share the blocks of one SlidingWindows
            got = windows.window(w)
            for t in range(max(0, steps - w + 1)):  # steps whose window fits: the rest is partial by contract
                np.testing.assert_array_equal(got[:, t], reduce(x[:, t:t + w], axis=1))
        shifted = shift_steps(x, shift, 7)
        for t in range(steps):
            np.testing.assert_array_equal(shifted[:, t], x[:, t - shift] if t >= shift else np.full(3, 7, x.dtype)
                                          if x.dtype != bool else np.ones(3, bool))


def test_segments_and_scores():
    codes = np.zeros((7, 6), dtype=np.int8)
    codes[2:5, 0] = 1
    codes[6, 5] = -1
    starts, ends = segment_bounds(codes)
    assert starts.tolist() == [0, 2, 5, 6] and ends.tolist() == [2, 5, 6, 7]
    truth = codes.copy()
    truth[4, 0] = 0  # prediction overshoots one step
    truth[6, 5] = 0  # and invents a gripper event
    assert false_segments(codes, truth) == (1, 4)
    assert step_accuracy(codes[None], truth[None], np.array([7])) == 5 / 7
    summary = label_summary([["stop", "stop", "move up"], ["stop"]])
    assert summary["histogram"] == {"stop": 3, "move up": 1}
    assert summary["segments_per_episode"] == [2, 1] and summary["mean_segment_length"] == 4 / 3
