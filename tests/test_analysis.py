"""Embedding analysis (Fig. 3) numbers and plot, and motion accuracy on a held-out fixture split."""

import numpy as np
import pytest
from test_policy import tiny_vla

from motionvla_jax import motion
from motionvla_jax.analysis import embeddings, motion_eval
from motionvla_jax.data import fixtures
from motionvla_jax.data.pipeline_config import PipelineConfig
from motionvla_jax.data.records import load_image
from motionvla_jax.data.stats import dataset_statistics
from motionvla_jax.policy import Policy
from motionvla_jax.tokens import QWEN, load_qwen_tokenizer


def test_confidence_ellipse_holds_95_percent_of_a_gaussian():
    rng = np.random.default_rng(0)
    angle = np.radians(30)
    rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    points = (rng.standard_normal((40000, 2)) * [3.0, 0.5]) @ rot.T + [1.0, -2.0]
    ellipse = embeddings.confidence_ellipse(points)
    centre, width, height, deg = ellipse
    np.testing.assert_allclose(centre, [1.0, -2.0], atol=0.05)
    np.testing.assert_allclose([width, height], [2 * 3.0 * np.sqrt(5.9915), 2 * 0.5 * np.sqrt(5.9915)], rtol=0.02)
    assert abs(((deg - 30) + 90) % 180 - 90) < 1.0
    assert abs(embeddings.inside_ellipse(points, ellipse).mean() - 0.95) < 0.005


def test_gap_is_centroid_distance_in_vocabulary_spreads():
    rng = np.random.default_rng(1)
    dim = 16
    vocab = rng.standard_normal((4000, dim)) * 0.5  # spread 0.5 * sqrt(16) = 2
    shift = np.zeros(dim)
    shift[0] = 6.0
    far = rng.standard_normal((256, dim)) * 0.1 + shift
    assert embeddings.centroid_gap(far, vocab) == pytest.approx(3.0, rel=0.03)
    ids = {"ordinary": np.arange(500), "motion": np.arange(4000), "action": np.arange(256)}
    rows = {"ordinary": rng.standard_normal((500, dim)), "motion": vocab, "action": far}
    result = embeddings.analyze_rows(rows, ids, {})
    near = embeddings.analyze_rows({**rows, "action": far - shift}, ids, {})
    assert result.gap == pytest.approx(3.0, rel=0.03) and near.gap < 0.1
    assert result.gap_2d > 2.0 and result.explained[0] > result.explained[1]


def test_embeddings_of_a_model_and_the_side_by_side_plot(tmp_path):
    tokenizer = load_qwen_tokenizer()
    model = tiny_vla()
    result = embeddings.analyze_model(model, tokenizer, num_ordinary=300, seed=0)
    motion_ids, labels = embeddings.motion_vocabulary(tokenizer)
    assert len(result.ids["action"]) == 256 and result.ids["action"][0] == QWEN.action_begin
    np.testing.assert_array_equal(result.ids["motion"], motion_ids)
    assert {"forward", "gri", "pper", "clockwise", "stop"} <= {labels[int(i)].strip() for i in motion_ids}
    assert len(result.ids["ordinary"]) == 300 and not set(result.ids["ordinary"]) & set(motion_ids.tolist())
    assert result.ids["ordinary"].max() < QWEN.endoftext
    table = np.asarray(model.llm.embed_tokens.embedding[...])
    expected = embeddings.centroid_gap(table[result.ids["action"]], table[motion_ids])
    assert result.gap == pytest.approx(expected, rel=1e-5)
    other = embeddings.analyze_model(tiny_vla(seed=1), tokenizer, num_ordinary=300, seed=0)
    out = embeddings.plot([("seed 0", result), ("seed 1", other)], str(tmp_path / "fig3.png"))
    from PIL import Image

    with Image.open(out) as image:
        assert image.size[0] > 1.8 * image.size[1]  # two panels side by side


def test_motion_accuracy_on_a_held_out_split_equals_a_per_step_loop(tmp_path):
    name = "bridge_orig"  # the fixture has a real held-out "val" split
    fixtures.write_fixture(name, tmp_path, num_episodes=1, seed=2, num_steps=(6, 7))
    stats = {name: dataset_statistics(name, str(tmp_path))}
    config = PipelineConfig(datasets=(name,), data_dir=str(tmp_path), stage="finetune", image_size=28,
                            augment=False, seq_len=112, log_every_s=3600.0)
    policy = Policy(tiny_vla(), config, stats)
    pipe = motion_eval.held_out_pipeline(policy, str(tmp_path), "val")
    report = motion_eval.evaluate_motion(policy, pipe, max_samples=4, batch_size=1, progress=False)
    assert report.split == "val" and report.samples == 4 and report.skipped == 0
    rows = motion_eval._rows(pipe, 4)
    hits, parts, l1, oracle = [], [], [], []
    for d, e, s in rows:  # the plain reference: one policy call per step, labels from the loader
        episode, labels = pipe.loader.episode(int(d), int(e))
        image = np.asarray(load_image(episode, int(s), 28))
        result = policy.infer(image, episode.instruction)
        hits.append(np.array_equal(result.motion_code, labels[int(s)]))
        parts.append(result.motion_code == labels[int(s)])
        l1.append(np.abs(result.action - episode.actions[int(s)]).mean())
        steer = policy.infer(image, episode.instruction, motion=motion.code_to_text(labels[int(s)]))
        oracle.append(np.abs(steer.action - episode.actions[int(s)]).mean())
    assert report.exact == pytest.approx(np.mean(hits))
    assert list(report.per_part.values()) == pytest.approx(np.mean(parts, axis=0).tolist())
    assert report.action_l1 == pytest.approx(np.mean(l1), rel=1e-5)
    assert report.oracle_action_l1 == pytest.approx(np.mean(oracle), rel=1e-5)
    out = motion_eval.plot_report([report], str(tmp_path / "motion.png"))
    assert (tmp_path / "motion.png").stat().st_size > 1000 and out.endswith(".png")
