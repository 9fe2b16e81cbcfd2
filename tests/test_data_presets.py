"""The paper's data setups: named presets and the JSON run files in configs/data/ load into valid configs."""

import json
from pathlib import Path

import pytest

from motionvla_jax.data import presets, registry

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs" / "data"


@pytest.mark.parametrize("path", sorted(CONFIG_DIR.glob("*.json")), ids=lambda p: p.name)
def test_every_run_file_is_a_valid_config_of_registered_datasets(path):
    config = presets.load_config(path, data_dir="/data")
    assert config.data_dir == "/data"
    assert all(name in registry.names() for name in config.datasets)
    stage = json.loads(path.read_text())["stage"]
    assert config.stage == stage and path.name.startswith({"pretrain": "pretrain", "finetune": "finetune",
                                                             "action_only": "action_only"}[stage])


def test_presets_match_the_paper():
    pre = presets.pretrain_oxe("/d")
    assert len(pre.datasets) == 7 and pre.stage == "pretrain"
    assert {"furniture_bench_dataset_converted_externally_to_rlds", "jaco_play"} <= set(pre.datasets)
    assert not set(pre.datasets) & set(presets.LIBERO_SUITES + presets.BRIDGE)  # held out for finetuning
    assert presets.finetune(presets.BRIDGE, "/d").stage == "finetune"
    assert presets.finetune(presets.LIBERO_SUITES[:1], "/d", with_motion=False).stage == "action_only"
    assert presets.load_config(CONFIG_DIR / "pretrain_oxe7.json", data_dir="/d").datasets == pre.datasets


def test_bad_run_files_name_the_file_and_field(tmp_path):
    bad = tmp_path / "typo.json"
    bad.write_text(json.dumps({"datasets": ["viola"], "stgae": "pretrain"}))
    with pytest.raises(ValueError, match=r"typo.json: unknown PipelineConfig field\(s\) \['stgae'\]"):
        presets.load_config(bad, data_dir="/d")
    bad.write_text(json.dumps({"datasets": ["viola"], "augment_config": {"crop_scal": 0.9}}))
    with pytest.raises(ValueError, match="augment_config: unknown AugmentConfig field"):
        presets.load_config(bad, data_dir="/d")
    bad.write_text(json.dumps({"datasets": ["viola"], "stage": "warmup"}))
    with pytest.raises(ValueError, match="stage"):
        presets.load_config(bad, data_dir="/d")
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        presets.load_config(bad, data_dir="/d")
    config = presets.load_config(CONFIG_DIR / "finetune_bridge.json", data_dir="/d",
                                 motion_config={"smooth_s": 0.0})
    assert config.motion_config.smooth_s == 0.0
