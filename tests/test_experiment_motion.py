"""Motion you can skip (a training option that drops the motion turn, a policy mode that acts without the motion
text), motion you can steer (the counting of ``sim.steer``), and the statistics over seeds x initial states."""

import numpy as np
import pytest

from motionvla_jax.experiment import stats


def test_motion_drop_rate_drops_the_motion_turn_from_that_share_of_samples(tmp_path):
    from motionvla_jax.data import fixtures, pipeline
    from motionvla_jax.tokens import PromptBuilder, load_qwen_tokenizer

    fixtures.write_fixture("metaworld_v3", tmp_path, num_episodes=2, seed=1, num_steps=(12, 14))
    header = PromptBuilder(load_qwen_tokenizer()).headers["motion"]

    config = pipeline.PipelineConfig(datasets=("metaworld_v3",), data_dir=str(tmp_path), stage="finetune",
                                     batch_size=32, seq_len=96, augment=False, log_every_s=3600.0,
                                     motion_drop_rate=0.5)
    batch = next(iter(pipeline.build_pipeline(config, process_index=0, process_count=1)))
    spoken = []
    for tokens, mask in zip(batch.tokens, batch.loss_mask):
        starts = [k for k in range(len(tokens) - len(header)) if (tokens[k:k + len(header)] == header).all()]
        spoken.append(bool(starts))
        # with the motion turn: motion text targets too; without: the 7 action tokens and their <|im_end|> only
        assert (mask.sum() > 8) if starts else (mask.sum() == 8)
    assert 0.2 < 1 - np.mean(spoken) < 0.8  # 32 samples at rate 0.5
    with pytest.raises(ValueError, match="motion_drop_rate"):
        pipeline.PipelineConfig(datasets=("metaworld_v3",), data_dir="", stage="action_only", motion_drop_rate=0.5)


def test_a_policy_can_act_without_speaking_motion():
    from test_policy import STATS, _image, data_config, tiny_vla

    from motionvla_jax.policy import Policy, PolicyInputError

    model = tiny_vla()
    speaking, silent = Policy(model, data_config(), STATS), Policy(model, data_config(), STATS, skip_motion=True)
    instruction = "open the drawer"
    # the silent prompt is the action-only one: instruction, then straight to the assistant's action tokens
    assert (silent.prompt_ids(instruction) == speaking.builder.for_inference(instruction, "action_only")).all()
    result = silent.infer(_image(0), instruction)
    assert result.motion == "" and result.action.shape == (7,) and np.isfinite(result.action).all()
    said = speaking.infer(_image(0), instruction)
    assert said.motion != "" and said.action.shape == (7,) and said.motion_code is not None
    with pytest.raises(PolicyInputError, match="skip_motion"):
        Policy(model, data_config(stage="action_only"), STATS, skip_motion=True)


def test_steering_counts_steps_that_moved_the_words_way():
    from motionvla_jax.sim.steer import WORDS, follows

    path = np.array([[0, 0, 0], [0, 0, 0.01], [0.004, 0, 0.012], [0.004, 0, 0.0121], [0.004, 0.02, 0.0121]])
    axis, sign = WORDS["move up"]
    # up by 1 cm (yes), forward more than up (no: not the main axis), up by 0.1 mm (no: below 2 mm), left (no)
    assert follows(path, axis, sign, 0.002).tolist() == [True, False, False, False]
    assert follows(path, *WORDS["move forward"], 0.002).tolist() == [False, True, False, False]
    assert not follows(path, *WORDS["move down"], 0.002).any()


def test_seed_statistics_and_paired_comparison():
    a = [np.array([[1, 1, 0, 1], [1, 0, 0, 1]]), np.array([[1, 1], [1, 1]])]  # 2 seeds; tasks of 4 and 2 states
    b = [np.array([[0, 1, 0, 0], [0, 1, 0, 0]]), np.array([[0, 1], [0, 1]])]
    s = stats.summarize(a)
    assert s["success"] == pytest.approx((5 / 8 + 1) / 2) and s["seeds"] == 2 and s["episodes"] == 12
    assert s["per_seed"] == pytest.approx([(3 / 4 + 1) / 2, (2 / 4 + 1) / 2])
    assert s["spread"] == pytest.approx(np.std(s["per_seed"], ddof=1))
    assert s["ci95"][0] <= s["success"] <= s["ci95"][1] and s == stats.summarize(a)  # reproducible
    assert stats.summarize([np.ones((3, 5))]) | {"per_seed": None} == {
        "success": 1.0, "spread": 0.0, "ci95": [1.0, 1.0], "seeds": 3, "episodes": 15, "per_seed": None}
    p = stats.paired(a, b)
    # per state, seed-averaged: task 1 A = (1, .5, 0, 1) vs B = (0, 1, 0, 0); task 2 A = (1, 1) vs B = (0, 1)
    assert (p["wins"], p["losses"], p["ties"]) == (3, 1, 2)
    assert p["delta"] == pytest.approx(100 * ((5 / 8 - 2 / 8) + (1 - 0.5)) / 2)
    assert p["ci95"][0] <= p["delta"] <= p["ci95"][1]
    assert stats.sign_test(3, 1) == pytest.approx(0.625) and stats.sign_test(0, 0) == 1.0
    assert stats.sign_test(10, 0) == pytest.approx(2 / 1024)
    with pytest.raises(ValueError, match="same tasks and initial states"):
        stats.paired(a, [b[0][:, :3], b[1]])
    runs = {0: [{"task": "t", "init": "t/s/1", "success": True}, {"task": "t", "init": "t/s/0", "success": False}],
            1: [{"task": "t", "init": "t/s/0", "success": True}, {"task": "t", "init": "t/s/1", "success": True}]}
    np.testing.assert_array_equal(stats.success_matrix(runs, "t"), [[0, 1], [1, 1]])  # states in one order
    with pytest.raises(ValueError, match="seed 1 was evaluated on other initial states"):
        stats.success_matrix({0: runs[0], 1: runs[1][:1]}, "t")
