"""Per-dataset motion labelers in the input pipeline: which signal each dataset's labels come from, a fixed
baseline tuned per dataset (the paper's "raw motion" ablation), and the config's JSON round trip."""

import dataclasses
import json

import numpy as np
import pytest

from motionvla_jax import motion
from motionvla_jax.data import registry, skips
from motionvla_jax.data.pipeline_config import MotionLabeler, PipelineConfig
from motionvla_jax.data.resolved import resolve_datasets
from motionvla_jax.config_io import from_dict


def test_bridge_is_labelled_from_its_actions_other_datasets_from_their_path():
    assert registry.get("bridge_orig").motion_signal == "actions"
    assert registry.get("viola").motion_signal == "states"
    assert registry.get("libero_spatial_no_noops").motion_signal == "states"


def test_per_dataset_labelers_validate_and_round_trip_through_json():
    config = PipelineConfig(datasets=("viola", "jaco_play"), data_dir="d", motion_labelers={
        "viola": {"method": "fixed", "fixed_relative_threshold": 0.6, "signal": "actions"},
        "jaco_play": MotionLabeler(config=motion.AdaptiveConfig(beta=0.0))})
    assert config.labeler_for("viola").method == "fixed"
    assert config.labeler_for("jaco_play").config.beta == 0.0
    back = from_dict(PipelineConfig, json.loads(json.dumps(dataclasses.asdict(config))))
    assert back == config
    assert PipelineConfig(datasets=("viola",), data_dir="d", motion_method="fixed").labeler_for("viola") == \
        MotionLabeler(method="fixed")
    with pytest.raises(ValueError, match="not in datasets"):
        PipelineConfig(datasets=("viola",), data_dir="d", motion_labelers={"taco_play": {}})
    with pytest.raises(ValueError, match="fixed_relative_threshold"):
        MotionLabeler(method="adaptive", fixed_relative_threshold=0.5)
    with pytest.raises(ValueError, match="signal must be one of"):
        MotionLabeler(signal="joints")
    with pytest.raises(ValueError, match="unknown FixedConfig field"):
        MotionLabeler(method="fixed", config={"beta": 1.0})


def test_pipeline_labels_each_dataset_with_its_own_labeler(tmp_path):
    from motionvla_jax.data import fixtures, records
    from motionvla_jax.data.sources import open_dataset

    fixtures.write_fixture("viola", tmp_path, num_episodes=2, seed=3)
    config = PipelineConfig(datasets=("viola",), data_dir=str(tmp_path), seq_len=96, log_every_s=3600.0,
                            motion_labelers={"viola": {"method": "fixed", "signal": "actions",
                                                       "fixed_relative_threshold": 0.5}})
    source = open_dataset("viola", str(tmp_path), "train")
    plan = resolve_datasets(config, skips.SkipCounter(["viola"]), {"viola": source})[0].plan
    assert plan.motion_signal == "actions"
    episode = source[0]
    q01, q99 = motion.action_stats(np.concatenate([source[i].actions for i in range(len(source))]))
    np.testing.assert_allclose(plan.motion_q99, q99, rtol=1e-6)
    theta = 0.5 * float(np.max(q99[:3] - q01[:3]) / 2)
    want = motion.label(episode.actions, 20.0, method="fixed", config=motion.FixedConfig(threshold=theta))
    np.testing.assert_array_equal(records.episode_motion_codes(episode, plan, config), want)
    states = resolve_datasets(dataclasses.replace(config, motion_labelers=()), skips.SkipCounter(["viola"]),
                              {"viola": source})[0].plan
    assert states.motion_signal == "states"  # the registry's default: the realized path
    assert not np.array_equal(states.motion_q99, plan.motion_q99)
