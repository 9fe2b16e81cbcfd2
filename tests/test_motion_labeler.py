"""Behaviour of `label` / `label_batch` / `from_states`: words, axes, scale and rate invariance, episode ends."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from motionvla_jax.motion import (AdaptiveConfig, FixedConfig, MotionInputError, action_stats, codes_to_texts,
                                  from_states, label, label_batch, window_steps)
from motionvla_jax.motion.synthetic import Condition, make_dataset

FPS = 10.0
Q01, Q99 = np.full(7, -1.0), np.full(7, 1.0)


def one_move(dim: int, value: float, steps: int = 30, start: int = 5, stop: int = 20) -> np.ndarray:
    actions = np.zeros((steps, 7))
    actions[:, 6] = 1.0
    actions[start:stop, dim] = value
    return actions


@pytest.mark.parametrize(("dim", "value", "text"), [
    (0, 0.5, "move forward"), (0, -0.5, "move backward"), (1, 0.5, "move left"), (1, -0.5, "move right"),
    (2, 0.5, "move up"), (2, -0.5, "move down"), (3, 0.5, "tilt up"), (3, -0.5, "tilt down"),
    (4, 0.5, "tilt up"), (4, -0.5, "tilt down"), (5, 0.5, "rotate counterclockwise"), (5, -0.5, "rotate clockwise"),
])
@pytest.mark.parametrize("method", ["adaptive", "fixed"])
def test_each_axis_gets_its_word(dim, value, text, method):
    config = FixedConfig(threshold=0.2, angle_divisor=1.0) if method == "fixed" else None
    texts = codes_to_texts(label(one_move(dim, value), FPS, Q01, Q99, method=method, config=config))
    assert texts[8:14] == [text] * 6
    assert texts[0] == "stop" and texts[-1] == "stop"
    assert set(texts) == {text, "stop"}


def test_roll_takes_priority_over_pitch_and_words_keep_their_order():
    actions = one_move(3, 0.5)
    actions[5:20, 4] = -0.5  # pitch down, hidden by roll up
    actions[5:20, 0] = 0.5
    actions[5:20, 1] = -0.5
    actions[5:20, 5] = -0.5
    actions[15:, 6] = 0.0
    texts = codes_to_texts(label(actions, FPS, Q01, Q99))
    assert texts[14] == "move forward right, tilt up, rotate clockwise, close gripper"


def test_gripper_word_comes_from_a_command_change_ahead():
    actions = np.zeros((20, 7))
    actions[:10, 6] = 1.0  # closes at step 10
    config = AdaptiveConfig(gripper_s=0.3, gripper_behind_s=0.0)
    codes = label(actions, FPS, Q01, Q99, config=config)
    assert np.flatnonzero(codes[:, 5]).tolist() == [7, 8, 9] and (codes[7:10, 5] == -1).all()
    back = label(actions, FPS, Q01, Q99, config=AdaptiveConfig(gripper_s=0.3, direction="backward"))
    assert np.flatnonzero(back[:, 5]).tolist() == [10, 11, 12]
    constant = np.zeros((20, 7))
    constant[:, 6] = 0.7
    assert not label(constant, FPS, Q01, Q99)[:, 5].any()
    assert codes_to_texts(label(constant, FPS, Q01, Q99)) == ["stop"] * 20


def test_episode_of_one_step_gets_one_label():
    for method in ("adaptive", "fixed"):
        codes = label(np.array([[0.9, 0, 0, 0, 0, 0, 1.0]]), FPS, Q01, Q99, method=method)
        assert codes.shape == (1, 6) and codes.dtype == np.int8
    assert codes_to_texts(label(np.array([[0.9, 0, 0, 0, 0, 0, 1.0]]), FPS, Q01, Q99)) == ["move forward"]


def test_last_steps_use_truncated_windows():
    # A move that runs to the very end: truncated windows keep their mean, so the last step is still moving.
    actions = one_move(0, 0.5, steps=20, start=5, stop=20)
    assert codes_to_texts(label(actions, FPS, Q01, Q99))[-1] == "move forward"


def test_forward_windows_start_labels_on_the_first_moving_step_backward_ones_later():
    actions = one_move(0, 0.5, steps=40, start=10, stop=30)
    fwd = AdaptiveConfig(extend=False)
    bwd = AdaptiveConfig(extend=False, direction="backward")
    first_fwd = np.flatnonzero(label(actions, FPS, Q01, Q99, config=fwd)[:, 0])[0]
    first_bwd = np.flatnonzero(label(actions, FPS, Q01, Q99, config=bwd)[:, 0])[0]
    assert first_fwd == 10
    assert first_bwd > first_fwd


def test_asymmetric_statistics_scale_keeps_zero_affine_does_not():
    actions = np.zeros((20, 7))
    actions[:, 6] = 1.0
    q01, q99 = np.r_[np.full(6, 0.0), 0.0], np.r_[np.full(6, 1.0), 1.0]  # all motion in + direction
    assert codes_to_texts(label(actions, FPS, q01, q99)) == ["stop"] * 20
    affine = codes_to_texts(label(actions, FPS, q01, q99, config=AdaptiveConfig(normalization="affine")))
    assert affine[0].startswith("move backward right down")  # zero maps to -1 under the literal map


def _synthetic_actions(seed: int, fps: float = 10.0) -> np.ndarray:
    cond = Condition("t", fps=fps, jitter=0.25, noise=0.02, num_episodes=1, segments=(4, 6))
    return make_dataset(cond, seed)[0].actions.astype(np.float64)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.lists(st.floats(-3, 3), min_size=6, max_size=6),
       st.sampled_from(["forward", "backward"]), st.booleans(), st.sampled_from(["group", "scale"]),
       st.sampled_from([0.0, 1.0]), st.sampled_from([0.0, 0.3]), st.booleans())
def test_scaling_the_pose_leaves_every_label_unchanged(seed, log_scale, direction, random_walk, normalization, drift,
                                                       min_segment, rotation):
    # "scale" normalizes each dimension on its own: any dimension may be rescaled. "group" (the default) keeps the
    # geometry of the position and of the rotation: x, y, z share one factor and roll, pitch, yaw another.
    rng = np.random.default_rng(seed)
    actions = rng.normal(size=(60, 7)) if random_walk else _synthetic_actions(seed)
    actions[:, 6] = (rng.random(len(actions)) < 0.5) if random_walk else actions[:, 6]
    scaled = actions.copy()
    factors = np.asarray(log_scale) if normalization == "scale" else np.repeat([log_scale[0], log_scale[3]], 3)
    scaled[:, :6] *= 10.0 ** factors
    config = AdaptiveConfig(direction=direction, normalization=normalization, drift_s=drift,  # drift: relative gate
                            min_segment_s=min_segment,
                            rotation_config=AdaptiveConfig(normalization=normalization) if rotation else None)
    want = label(actions, FPS, *action_stats(actions), config=config)
    got = label(scaled, FPS, *action_stats(scaled), config=config)
    np.testing.assert_array_equal(got, want)


def test_same_motion_at_5_and_20_hz_gets_the_same_labels_in_time():
    # Segments of whole half-seconds, no noise: both rates sample the same motion.
    plan = [((1, 0, 0), 2.0), ((0, 0, 0), 1.0), ((0, -1, 1), 1.5), ((0, 0, 0), 1.0), ((0, 0, 0.3), 3.0)]
    labels = {}
    for fps in (5.0, 20.0):
        rows = [np.tile(np.r_[np.asarray(v) * 0.1 / fps, 0, 0, 0, 1.0], (int(d * fps), 1)) for v, d in plan]
        actions = np.concatenate(rows)
        codes = label(actions, fps, *action_stats(actions))
        labels[fps] = codes[(np.arange(0, 8.4, 0.05) * fps).astype(int)]  # the same instants
    agree = np.all(labels[5.0] == labels[20.0], axis=-1).mean()
    assert agree >= 0.93


def test_fixed_method_ignores_statistics_and_uses_raw_units():
    actions = one_move(0, 0.005)
    assert codes_to_texts(label(actions, FPS, method="fixed"))[10] == "stop"  # 3 steps of 0.005 < 0.03
    assert codes_to_texts(label(actions, FPS, method="fixed", config=FixedConfig(threshold=0.01)))[10] == \
        "move forward"


def test_fixed_l1_cap_drops_minor_axes_and_perfect_diagonal():
    cfg = FixedConfig(threshold=0.03)
    actions = np.zeros((4, 7))
    actions[0, :3] = (0.05, 0.04, 0.04)  # one step carries the whole window delta
    assert codes_to_texts(label(actions, FPS, method="fixed", config=cfg))[0] == "move forward"
    actions[0, :3] = (0.06, -0.06, 0.06)  # scaled to exactly 0.03 each: strict comparisons give nothing
    assert codes_to_texts(label(actions, FPS, method="fixed", config=cfg))[0] == "stop"


def ecot_labels(states: np.ndarray, theta: float = 0.03) -> list[list[int]]:
    """ECoT's state labeller as REFERENCE_ALGORITHMS.md §1.2-1.4 describes it, for steps 0 .. T-2."""
    out = []
    for i in range(len(states) - 1):
        move = states[min(i + 3, len(states) - 1)] - states[i]
        norm = np.abs(move[:3]).sum()
        if norm > 3 * theta:
            move[:3] *= 3 * theta / norm
        move[3:6] /= 10
        sign = [1 if m > theta else (-1 if m < -theta else 0) for m in move]
        out.append(sign[:3] + [sign[3] if sign[3] else sign[4], sign[5], sign[6]])
    return out


@settings(max_examples=40, deadline=None)
@given(st.integers(2, 40), st.integers(0, 10_000))
def test_fixed_method_on_state_paths_matches_ecot(steps, seed):
    rng = np.random.default_rng(seed)
    states = np.cumsum(rng.normal(0, 0.03, size=(steps, 7)), axis=0)
    states[:, 3:6] *= 3
    states[:, 6] = rng.random(steps) < 0.5
    codes = label(from_states(states), 5.0, method="fixed")
    want = ecot_labels(states.astype(np.float32).astype(np.float64))
    np.testing.assert_array_equal(codes, np.array(want + want[-1:]))  # ECoT repeats the last label


def test_from_states_differences_pose_and_keeps_gripper():
    states = np.array([[0, 0, 0, 0, 0, 3.1, 1], [0.1, 0, 0, 0, 0, -3.1, 1], [0.3, 0, 0, 0, 0, -3.0, 0]], float)
    out = from_states(states)
    assert out.dtype == np.float32 and out.shape == (3, 7)
    np.testing.assert_allclose(out[:, 0], [0.1, 0.2, 0.0], atol=1e-6)
    np.testing.assert_allclose(out[0, 5], 2 * np.pi - 6.2, atol=1e-5)  # yaw wraps across ±pi
    np.testing.assert_array_equal(out[:, 6], [1, 1, 0])


@pytest.mark.parametrize(("actions", "kwargs", "match"), [
    (np.zeros((5, 6)), {}, r"expected shape \[T, 7\]"),
    (np.zeros((0, 7)), {}, "episode 4, field 'actions': the episode is empty"),
    (np.where(np.arange(35).reshape(5, 7) == 16, np.nan, 0.0), {}, "episode 4, step 2, field 'actions'"),
    (np.zeros((5, 7)), {"fps": 0.0}, "control frequency must be > 0"),
    (np.zeros((5, 7)), {"fps": float("nan")}, "control frequency must be > 0"),
    (np.zeros((5, 7)), {"q01": None}, "needs q01 and q99"),
    (np.zeros((5, 7)), {"q01": np.full(7, 2.0)}, "q99 < q01 in dimension 0"),
])
def test_bad_input_names_source_episode_step_and_field(actions, kwargs, match):
    args = {"fps": FPS, "q01": Q01, "q99": Q99} | kwargs
    with pytest.raises(MotionInputError, match=match) as err:
        label(actions, args["fps"], args["q01"], args["q99"], source="data.npz", episode=4)
    assert str(err.value).startswith("data.npz")


def test_label_batch_checks_lengths():
    with pytest.raises(MotionInputError, match="episode 1, field 'lengths': length 0 is outside 1..3"):
        label_batch(np.zeros((2, 3, 7)), np.array([3, 0]), FPS, Q01, Q99)
    with pytest.raises(MotionInputError, match="expected 2 integers"):
        label_batch(np.zeros((2, 3, 7)), np.array([3.0, 1.0]), FPS, Q01, Q99)
    # NaN in the padding is not an error: only real steps are checked.
    batch = np.zeros((2, 3, 7))
    batch[1, 2] = np.nan
    assert label_batch(batch, np.array([3, 2]), FPS, Q01, Q99).shape == (2, 3, 6)


def test_configs_reject_bad_values_with_clear_messages():
    with pytest.raises(ValueError, match="AdaptiveConfig: windows must satisfy fast_s <= mid_s <= slow_s"):
        AdaptiveConfig(fast_s=1.0, mid_s=0.5)
    with pytest.raises(ValueError, match="AdaptiveConfig: smooth_s must be >= 0 seconds"):
        AdaptiveConfig(smooth_s=-0.1)
    with pytest.raises(ValueError, match="AdaptiveConfig: direction must be 'forward' or 'backward'"):
        AdaptiveConfig(direction="sideways")
    with pytest.raises(ValueError, match="FixedConfig: threshold must be > 0"):
        FixedConfig(threshold=0.0)
    with pytest.raises(TypeError, match="needs a FixedConfig"):
        label(np.zeros((3, 7)), FPS, method="fixed", config=AdaptiveConfig())
    assert window_steps(0.3, 10.0) == 3 and window_steps(0.01, 5.0) == 1
