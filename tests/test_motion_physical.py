"""The labeler's mechanisms for real trajectories (state input, command gaps, controller lag, the gripper span,
the last step) and a smoke run of the physical benchmark's annotator and scoring code."""

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from motionvla_jax.motion import (STATE_CONFIG, AdaptiveConfig, FixedConfig, MotionInputError, action_stats,
                                  codes_to_texts, default_config, label, state_signal)

ROOT = Path(__file__).resolve().parents[1]
FPS = 20.0
Q01, Q99 = np.full(7, -1.0), np.full(7, 1.0)
BARE = dict(smooth_s=0.0, gripper_s=0.1, gripper_behind_s=0.0, gap_s=0.0, delay_s=0.0)


def pulses(steps=60, on=1, off=3, start=10, stop=40):
    actions = np.zeros((steps, 7))
    actions[:, 6] = 1.0
    for t in range(start, stop, on + off):
        actions[t:t + on, 0] = 1.0
    return actions


def test_gap_s_makes_a_key_pulse_train_one_motion():
    actions = pulses()
    plain = codes_to_texts(label(actions, FPS, Q01, Q99, config=AdaptiveConfig(**BARE, fast_s=0.4, mid_s=0.4,
                                                                               slow_s=0.8, move_threshold=0.1)))
    held = codes_to_texts(label(actions, FPS, Q01, Q99, config=AdaptiveConfig(**dict(BARE, gap_s=0.15), fast_s=0.4,
                                                                              mid_s=0.4, slow_s=0.8,
                                                                              move_threshold=0.1)))
    assert "stop" in plain[12:36]  # the every-step tests see the gaps
    assert held[12:36] == ["move forward"] * 24


def test_delay_s_shifts_pose_words_but_not_the_gripper():
    actions = np.zeros((40, 7))
    actions[:, 6] = 1.0
    actions[10:20, 2] = 0.8
    actions[25:, 6] = 0.0
    base = label(actions, FPS, Q01, Q99, config=AdaptiveConfig(**BARE))
    late = label(actions, FPS, Q01, Q99, config=AdaptiveConfig(**dict(BARE, delay_s=0.15)))
    np.testing.assert_array_equal(late[3:, :5], base[:-3, :5])
    assert not late[:3, :5].any()
    np.testing.assert_array_equal(late[:, 5], base[:, 5])


def test_gripper_word_spans_the_guides_steps_around_the_change():
    actions = np.zeros((30, 7))
    actions[:12, 6] = 1.0  # the command takes its new value at c = 12
    for fps, want in ((20.0, list(range(10, 16))), (10.0, [11, 12, 13])):
        codes = label(actions, fps, Q01, Q99)  # the defaults: 0.1 s ahead, 0.2 s behind
        assert np.flatnonzero(codes[:, 5]).tolist() == want and (codes[want, 5] == -1).all()


@pytest.mark.parametrize("method", ["adaptive", "fixed"])
def test_last_step_continues_the_final_motion(method):
    states = np.zeros((20, 7))
    states[:, 0] = np.arange(20) * 0.05  # moving forward to the very last state
    states[:, 6] = 1.0
    config = FixedConfig() if method == "fixed" else AdaptiveConfig()
    signal = state_signal(states[:, :3], states)
    assert signal[-1, 0] == 0  # no realized step after the last state ...
    assert codes_to_texts(label(signal, FPS, Q01 * 0.05, Q99 * 0.05, method=method, config=config))[-1] == \
        "move forward"  # ... yet the last step continues the motion
    off = FixedConfig(repeat_last=False) if method == "fixed" else AdaptiveConfig(continue_last=False, smooth_s=0,
                                                                                  delay_s=0, gap_s=0)
    assert codes_to_texts(label(signal, FPS, Q01 * 0.05, Q99 * 0.05, method=method, config=off))[-1] == "stop"


@pytest.mark.parametrize("speed, moves, drift_only", [(0.015, False, False), (0.03, True, True), (0.2, True, False)])
def test_state_speed_floor_is_in_metres_per_second(speed, moves, drift_only):
    """The state preset's gates are physical. After a fast move that sets the dataset's range, a steady creep to
    the left at 1.5 cm/s is stop; at 3 cm/s (the guide: a drift of 2-3 cm/s held for about a second is motion)
    it is below the 6 cm/s speed floor and a move by the drift window only; 20 cm/s is a move either way. Where
    the creep is the dataset's largest motion, the scale-free action defaults call even 1.5 cm/s a move."""
    steps = 120
    step = np.zeros((steps, 3))
    step[:20, 0] = 0.2 / FPS  # fast forward, then rest
    step[40:110, 1] = speed / FPS  # then the creep
    actions = np.zeros((steps, 7))
    actions[:, 6] = 1.0
    signal = state_signal(np.cumsum(step, axis=0), actions, np.zeros((steps, 3)))
    q01, q99 = action_stats(signal)
    physical = codes_to_texts(label(signal, FPS, q01, q99, config=default_config("states")))
    no_drift = codes_to_texts(label(signal, FPS, q01, q99, config=replace(default_config("states"), drift_s=0.0)))
    assert physical[5:15] == no_drift[5:15] == ["move forward"] * 10
    assert physical[50:100] == (["move left"] if moves else ["stop"]) * 50
    assert no_drift[50:100] == (["stop"] if drift_only or not moves else ["move left"]) * 50
    creep = signal[40:]  # the creep alone
    relative = codes_to_texts(label(creep, FPS, *action_stats(creep), config=AdaptiveConfig()))
    assert relative[10:60] == ["move left"] * 50


def test_drift_window_is_steady_and_straight():
    """The drift window names a slow steady drift in tremor, but not tremor alone, a pause before a fast move
    (not steady), or a slow drift inside a sway (not straight)."""
    rng = np.random.default_rng(0)
    steps = 160
    base = rng.normal(0.0, 0.0008, size=(steps, 3))  # tremor: 1.6 cm/s per axis of per-step jitter at 20 Hz
    base[130:150, 2] += 0.3 / FPS  # a fast move up at the end sets the dataset's range
    actions = np.zeros((steps, 7))
    actions[:, 6] = 1.0

    def texts(step_m: np.ndarray, config=default_config("states")) -> list[str]:
        signal = state_signal(np.cumsum(step_m, axis=0), actions, np.zeros((steps, 3)))
        return codes_to_texts(label(signal, FPS, *action_stats(signal), config=config))

    drift = base.copy()
    drift[20:80, 1] += 0.035 / FPS  # 3.5 cm/s to the left for 3 s
    assert texts(drift)[30:70].count("move left") >= 32
    assert texts(drift, replace(default_config("states"), drift_s=0.0))[30:70].count("move left") <= 4
    assert texts(base)[:120].count("stop") >= 115
    fast = base.copy()
    fast[90:120, 0] += 0.3 / FPS  # rest, then 30 cm/s forward
    assert set(texts(fast)[50:86]) == {"stop"}
    zigzag = base.copy()  # 3 cm/s to the left while swaying 4.5 cm/s forward and back every 0.25 s
    zigzag[20:80, 1] += 0.03 / FPS
    zigzag[20:80, 0] += 0.045 / FPS * np.sign(np.sin((np.arange(60) + 0.5) * np.pi / 5))
    assert texts(zigzag)[30:70].count("stop") >= 36
    assert texts(zigzag, replace(default_config("states"), drift_straight=0.0))[30:70].count("move left") >= 36


def test_default_configs_per_signal():
    assert default_config("actions") == AdaptiveConfig()  # no floors: action units are a dataset's convention
    assert AdaptiveConfig().move_floor is None and AdaptiveConfig().angle_floor is None
    assert default_config("states") is STATE_CONFIG and STATE_CONFIG.move_floor > 0 and STATE_CONFIG.angle_floor > 0
    no_euler = default_config("states", euler=False)  # rotation from the actions: relative rotation gate
    assert no_euler.angle_floor is None and no_euler.angle_threshold == AdaptiveConfig().angle_threshold
    assert no_euler.move_floor == STATE_CONFIG.move_floor
    with pytest.raises(ValueError, match="signal must be"):
        default_config("images")
    with pytest.raises(ValueError, match="move_floor must be None or >= 0"):
        AdaptiveConfig(move_floor=-0.1)


def test_state_signal_uses_the_path_and_the_actions_rotation_without_euler():
    pos = np.cumsum(np.full((5, 3), 0.01), axis=0)
    actions = np.zeros((5, 7))
    actions[:, 5] = 0.3
    actions[:, 6] = [1, 1, 0, 0, 0]
    out = state_signal(pos, actions)
    np.testing.assert_allclose(out[:4, :3], 0.01, atol=1e-7)
    np.testing.assert_allclose(out[:, 5], 0.3, atol=1e-7)
    np.testing.assert_array_equal(out[:, 6], actions[:, 6])
    euler = np.zeros((5, 3))
    euler[:, 2] = np.linspace(3.0, 3.4, 5)  # yaw crosses +pi: differenced on the circle
    wrapped = (euler[:, 2] + np.pi) % (2 * np.pi) - np.pi
    euler[:, 2] = wrapped
    np.testing.assert_allclose(state_signal(pos, actions, euler)[:4, 5], 0.1, atol=1e-5)
    with pytest.raises(MotionInputError, match="episode 3, field 'eef_pos'"):
        state_signal(pos[:4], actions, episode=3)


def test_cli_labels_the_realized_path_with_signal_states(tmp_path, capsys):
    from motionvla_jax.cli import main

    pos = np.zeros((40, 3))
    pos[10:, 1] = np.minimum(np.arange(30) * 0.01, 0.15)  # moves left for 15 steps, then rests
    actions = np.zeros((40, 7))
    actions[:, 6] = 1.0
    actions[:, 0] = 0.5  # the command says "forward": the path decides
    path = tmp_path / "ep.npz"
    np.savez(path, actions=actions, eef_pos=pos, fps=20.0)
    out = tmp_path / "labels.jsonl"
    assert main(["motion", "label", str(path), "--signal", "states", "--out", str(out)]) == 0
    lines = out.read_text().splitlines()
    assert len(lines) == 40 and '"move left"' in lines[15] and '"stop"' in lines[35]
    np.savez(path, actions=actions, fps=20.0)
    assert main(["motion", "label", str(path), "--signal", "states", "--out", str(out)]) == 2
    assert "needs a field 'eef_pos'" in capsys.readouterr().err
    pos[3, 1] = np.nan
    np.savez(path, actions=actions, eef_pos=pos, fps=20.0, episode_ends=np.array([2, 40]))
    assert main(["motion", "label", str(path), "--signal", "states", "--out", str(out)]) == 2
    assert "episode 1, step 1" in capsys.readouterr().err


def test_physical_benchmark_annotator_and_scores_smoke():
    sys.path.insert(0, str(ROOT / "benchmarks" / "motion_physical"))
    try:
        import annotate
        import bench
    finally:
        sys.path.pop(0)
    n = 60
    pos = np.zeros((n, 3))
    pos[10:30, 0] = np.arange(20) * 0.01  # 20 cm/s forward for 1 s, with a little y
    pos[10:30, 1] = np.arange(20) * 0.001
    pos[30:, :2] = pos[29, :2]
    quat = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    grip = np.ones(n)
    grip[45:] = 0.0
    truth = annotate.annotate(pos, quat, grip, FPS)
    texts = codes_to_texts(truth)
    assert texts[15] == "move forward" and texts[5] == "stop" and texts[38] == "stop"
    assert texts[43:49] == ["close gripper"] * 6 and texts[42] == texts[49] == "stop"
    acc = bench.rates(bench.scores([truth], [truth], FPS))
    assert acc["exact"] == 1.0 and acc["overseg"] == 1.0
    shifted = np.roll(truth, 1, axis=0)
    loose = bench.rates(bench.scores([shifted], [truth], FPS))
    assert loose["exact"] < 1.0 and loose["tol"] == 1.0


def test_min_segment_s_keeps_one_stroke_through_a_pause_a_reversal_and_a_wobble():
    """A segment is one intention: a brief pause, a short reversal and a short extra word inside a stroke continue
    the stroke; a short motion between two rests and a rest at the episode's start stay as they are."""
    steps = 100
    actions = np.zeros((steps, 7))
    actions[:, 6] = 1.0
    actions[10:30, 0] = 0.8  # forward ...
    actions[30:33, 0] = 0.0  # ... a 0.15 s pause ...
    actions[33:50, 0] = 0.8  # ... forward again ...
    actions[50:53, 0] = -0.8  # ... a 0.15 s reversal ...
    actions[53:60, 0] = 0.8
    actions[60:63, 1] = 0.8  # ... a 0.15 s sideways wobble ...
    actions[63:70, 0] = 0.8
    actions[85:89, 2] = 0.8  # a short move up between two rests
    bare = AdaptiveConfig(**dict(BARE, gap_s=0.0), mid_s=0.1, slow_s=0.1, move_threshold=0.05)
    plain = codes_to_texts(label(actions, FPS, Q01, Q99, config=bare))
    joined = codes_to_texts(label(actions, FPS, Q01, Q99, config=replace(bare, min_segment_s=0.3)))
    assert {"stop", "move backward", "move left"} <= set(plain[10:70])
    assert joined[:10] == ["stop"] * 10 and joined[10:70] == ["move forward"] * 60
    assert joined[85:89] == plain[85:89] == ["move up"] * 4 and joined[70:85] == ["stop"] * 15


def test_rotation_config_gives_the_tilt_and_rotate_words():
    rng = np.random.default_rng(3)
    actions = rng.normal(0.0, 0.3, size=(80, 7)) * (rng.random((80, 1)) < 0.6)
    actions[:, 6] = 1.0
    q01, q99 = action_stats(actions)
    own = label(actions, FPS, q01, q99, config=STATE_CONFIG)
    other = label(actions, FPS, q01, q99, config=AdaptiveConfig())
    both = label(actions, FPS, q01, q99, config=replace(STATE_CONFIG, rotation_config=AdaptiveConfig()))
    np.testing.assert_array_equal(both[:, [0, 1, 2, 5]], own[:, [0, 1, 2, 5]])
    np.testing.assert_array_equal(both[:, 3:5], other[:, 3:5])
    assert not np.array_equal(own[:, 3:5], other[:, 3:5])  # the two configs do label rotation differently here
    with pytest.raises(ValueError, match="rotation_config must be None or an AdaptiveConfig"):
        AdaptiveConfig(rotation_config=replace(STATE_CONFIG, rotation_config=AdaptiveConfig()))
    # A saved config (JSON, through the one decoder) comes back equal, its nested rotation config included.
    import dataclasses
    import json

    from motionvla_jax.config_io import from_dict
    from motionvla_jax.data.pipeline_config import MotionLabeler

    no_euler = default_config("states", euler=False)
    saved = json.loads(json.dumps(dataclasses.asdict(MotionLabeler(config=no_euler))))
    assert from_dict(MotionLabeler, saved).config == no_euler
    with pytest.raises(ValueError, match=r"rotation_config: unknown field\(s\) \['bogus'\]"):
        AdaptiveConfig(rotation_config={"bogus": 1})


def _physical_modules():
    sys.path.insert(0, str(ROOT / "benchmarks" / "motion_physical"))
    try:
        import annotate
        import operators
    finally:
        sys.path.pop(0)
    return annotate, operators


def test_annotator_keeps_one_intention_through_a_reversal_and_a_hesitation():
    """R10: the short return of an overshoot and a 0.3 s hesitation stay inside the stroke; R11: no segment of the
    truth is shorter than 0.15 s; a long reversal is a segment of its own."""
    annotate, _ = _physical_modules()

    def texts(steps_m):
        pos = np.concatenate([np.zeros((1, 3)), np.cumsum(steps_m, axis=0)])
        return codes_to_texts(annotate.annotate(pos, None, np.ones(len(pos)), FPS))

    step = np.zeros((90, 3))
    step[10:30, 0] = 0.2 / FPS  # forward 20 cm/s for 1 s
    step[30:36, 0] = -0.1 / FPS  # back 3 cm in 0.3 s: an overshoot's return
    overshoot = texts(step)
    assert overshoot[12:34] == ["move forward"] * 22 and "move backward" not in overshoot
    step[30:36, 0] = 0.0  # a 0.3 s rest, then forward again
    step[36:56, 0] = 0.2 / FPS
    hesitation = texts(step)
    assert hesitation[12:54] == ["move forward"] * 42
    step[30:50, 0] = -0.2 / FPS  # a full reversal: its own segment
    step[50:56, 0] = 0.0
    assert texts(step)[35:45] == ["move backward"] * 10
    from motionvla_jax.motion.segments import segment_bounds
    starts, ends = segment_bounds(annotate.annotate(np.cumsum(np.random.default_rng(0).normal(0, 0.004, (200, 3)),
                                                              axis=0), None, np.ones(200), FPS))
    assert (ends - starts).min() >= 3  # 0.15 s at 20 Hz


def test_human_operators_are_seeded_and_in_range():
    _, operators = _physical_modules()
    home = np.array([0.0, 0.0, 1.0])

    def run(seed):
        op = operators.BimanualOperator(np.random.default_rng(seed), [home, home + [0, 0.4, 0]])
        return np.array([op.act([home, home + [0, 0.4, 0]]) for _ in range(400)])

    commands = run(1)
    assert commands.shape == (400, 14) and np.abs(commands).max() <= 1.0
    np.testing.assert_array_equal(commands, run(1))
    human = operators.HumanOperator(np.random.default_rng(2), home)
    single = np.array([human.act(home) for _ in range(400)])
    moving = np.linalg.norm(single[:, :3], axis=1) > 0.1
    assert 0.2 < moving.mean() < 0.9  # strokes and pauses
    assert np.abs(single[:, 3:6]).max() > 0  # the wrist turns along
