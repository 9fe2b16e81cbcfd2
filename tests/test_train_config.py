"""The one training config type and its preset registry: the paper's hyperparameters, JSON round trips, tyro
overrides by dotted path, and bad values as one line naming the field."""

import json

import pytest

from motionvla_jax import cli
from motionvla_jax.train import presets
from motionvla_jax.train.cli import resolve
from motionvla_jax.train.config import MeshConfig, OptimConfig, TrainConfig, TrainConfigError, validate_runtime


def test_registry_covers_sizes_stages_and_mixtures_the_paper_uses():
    names = set(presets.names())
    for size in ("tiny", "0.5b", "1.5b", "3b"):
        assert f"{size}-pretrain-oxe7" in names
        assert f"{size}-pretrain-oxe7-rawmotion" in names
        for mixture in ("libero_spatial", "libero_object", "libero_goal", "libero_10", "bridge"):
            assert f"{size}-finetune-{mixture}" in names and f"{size}-action_only-{mixture}" in names
    # Stage 1 never trains on the finetuning benchmarks, and stage 2 never on the OXE mixture.
    assert "0.5b-pretrain-libero_spatial" not in names and "0.5b-finetune-oxe7" not in names


def test_presets_hold_the_papers_hyperparameters():
    pre, fine, wo = (presets.get(n) for n in ("3b-pretrain-oxe7", "0.5b-finetune-libero_goal",
                                               "1.5b-action_only-bridge"))
    assert (pre.batch_size, fine.batch_size, wo.batch_size) == (2048, 512, 512)
    assert pre.optim.lr == fine.optim.lr == 2e-5 and pre.optim.clip_norm == 1.0
    assert (pre.stage, fine.stage, wo.stage) == ("pretrain", "finetune", "action_only")
    assert pre.data.datasets == presets.MIXTURES["oxe7"] and len(pre.data.datasets) == 7
    assert fine.data.datasets == ("libero_goal_no_noops",) and wo.data.datasets == ("bridge_orig",)
    assert pre.model.llm.hidden == 2048 and fine.model.llm.hidden == 896 and fine.data.image_size == 224
    assert fine.model.llm.dtype == "bfloat16" and fine.model.llm.param_dtype == "float32"
    raw = presets.get("0.5b-pretrain-oxe7-rawmotion").data
    assert [raw.labeler_for(n).method for n in raw.datasets] == ["fixed"] * 7
    assert raw.labeler_for("jaco_play").fixed_relative_threshold == 0.5
    assert presets.get("0.5b-pretrain-oxe7").data.labeler_for("jaco_play").method == "adaptive"
    tiny = presets.get("tiny-finetune-libero_spatial")
    assert tiny.model.llm.vocab == 151936 and tiny.model.action_begin == 151665 and tiny.data.image_size == 28


@pytest.mark.parametrize("name", ["tiny-finetune-libero_spatial", "3b-pretrain-oxe7", "0.5b-pretrain-oxe7-rawmotion"])
def test_config_json_round_trip(name):
    config = presets.get(name)
    text = json.dumps(config.to_dict())
    assert TrainConfig.from_dict(json.loads(text)) == config


def test_from_dict_names_unknown_and_bad_fields():
    data = presets.get("tiny-finetune-libero_spatial").to_dict()
    data["optim"]["lrr"] = 1.0
    with pytest.raises(TrainConfigError, match=r"run.json: optim: unknown field\(s\) \['lrr'\]"):
        TrainConfig.from_dict(data, source="run.json")
    data = presets.get("tiny-finetune-libero_spatial").to_dict()
    data["steps"] = 0
    with pytest.raises(TrainConfigError, match="run.json: steps: must be >= 1"):
        TrainConfig.from_dict(data, source="run.json")


def test_tyro_overrides_any_field_by_dotted_path():
    config = resolve("tiny-pretrain-oxe7", ["--optim.lr", "1e-5", "--data.datasets", "jaco_play", "--steps", "3",
                                            "--model.llm.remat", "full"])
    assert config.optim.lr == 1e-5 and config.data.datasets == ("jaco_play",) and config.steps == 3
    assert config.model.llm.remat == "full" and config.name == "tiny-pretrain-oxe7"


def test_values_are_validated_on_construction():
    with pytest.raises(TrainConfigError, match="optim.lr: must be > 0"):
        OptimConfig(lr=0.0)
    with pytest.raises(TrainConfigError, match="optim.freeze: '\\(' is not a regular expression"):
        OptimConfig(freeze=("(",))
    base = presets.get("tiny-finetune-libero_spatial")
    with pytest.raises(TrainConfigError, match="data.image_size: 224 differs from the model's image size 28"):
        base.replace(data=base.data.__class__(**{**base.data.__dict__, "image_size": 224}))
    with pytest.raises(TrainConfigError, match="max_targets: 200 must be below data.seq_len"):
        base.replace(max_targets=200)


def test_runtime_checks_name_the_field():
    base = presets.get("tiny-finetune-libero_spatial")
    with_data = base.replace(data=base.data.__class__(**{**base.data.__dict__, "data_dir": "/d"}))
    assert validate_runtime(with_data, num_devices=8, process_count=1) == (1, 8, 1)
    with pytest.raises(TrainConfigError, match="mesh: data=2,fsdp=2,model=4 needs 16 devices, but 8"):
        validate_runtime(with_data.replace(mesh=MeshConfig.parse("data=2,fsdp=2,tensor=4")), num_devices=8,
                         process_count=1)
    with pytest.raises(TrainConfigError, match=r"batch_size: 6 is not divisible by the 4 batch shards"):
        validate_runtime(with_data.replace(batch_size=6, mesh=MeshConfig(data=1, fsdp=4, model=2)), num_devices=8,
                         process_count=1)
    # micro_batch_per_device is a cap: the fewest micro-batches that keep each shard under it.
    assert with_data.replace(batch_size=48, micro_batch_per_device=4).grad_accum(8) == 2
    assert with_data.replace(batch_size=40, micro_batch_per_device=2).grad_accum(8) == 5
    assert with_data.replace(batch_size=8, micro_batch_per_device=3).grad_accum(8) == 1
    with pytest.raises(TrainConfigError, match="data.data_dir: is empty: pass --data-dir"):
        validate_runtime(base, num_devices=8, process_count=1)
    big = presets.get("0.5b-pretrain-oxe7")
    assert big.grad_accum(8) == 2048 // (16 * 8) and big.grad_accum(64) == 2
    assert presets.get("0.5b-finetune-libero_spatial").grad_accum(64) == 1  # 8 rows per device: no accumulation


def test_mesh_flag_parses_tensor_as_model_axis():
    assert MeshConfig.parse("data=2,fsdp=2,tensor=2").sizes == (2, 2, 2)
    assert MeshConfig.parse("fsdp=-1").resolve(8) == (1, 8, 1)
    with pytest.raises(TrainConfigError, match="mesh: expected axis=size"):
        MeshConfig.parse("pipeline=2")


def _run_cli(argv, capsys):
    code = cli.main(argv)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_cli_prints_resolved_config_and_refuses_bad_input_in_one_line(capsys, tmp_path):
    code, out, _ = _run_cli(["train", "tiny-finetune-libero_spatial", "--print-config", "--optim.lr", "3e-4",
                             "--data-dir", "/data", "--mesh", "data=2,fsdp=-1"], capsys)
    printed = json.loads(out)
    assert code == 0 and printed["optim"]["lr"] == 3e-4 and printed["data"]["data_dir"] == "/data"
    assert printed["mesh"] == {"data": 2, "fsdp": -1, "model": 1}
    for argv, message in (
        (["train", "tiny-finetune-libero_spatal", "--workdir", str(tmp_path)],
         "unknown training preset 'tiny-finetune-libero_spatal'; did you mean tiny-finetune-libero_spatial"),
        (["train", "tiny-finetune-libero_spatial", "--workdir", str(tmp_path)], "data.data_dir: is empty"),
        (["train", "tiny-finetune-libero_spatial", "--data-dir", "/d"], "--workdir DIR is required"),
        (["train", "tiny-finetune-libero_spatial", "--workdir", str(tmp_path), "--data-dir", "/d", "--mesh",
          "data=3"], "mesh: data=3,fsdp=1,model=1 needs 3 devices, but 8 are available"),
    ):
        code, _, err = _run_cli(argv, capsys)
        assert code == 2, argv
        lines = [line for line in err.splitlines() if line.strip()]
        assert len(lines) == 1 and message in lines[0] and "Traceback" not in err, err


def test_sweep_dry_run_prints_one_launch_per_size(capsys, tmp_path):
    code, out, _ = _run_cli(["sweep", "{size}-finetune-libero_spatial", "--root", str(tmp_path), "--launcher",
                             "slurm", "--nodes", "2", "--dry-run", "--data-dir", "/d", "--", "--optim.lr", "1e-5"],
                            capsys)
    commands = [line for line in out.splitlines() if line.startswith("sbatch")]
    assert code == 0 and len(commands) == 3
    for size, command in zip(("0.5b", "1.5b", "3b"), commands):
        assert f"train {size}-finetune-libero_spatial --workdir {tmp_path}/{size}-finetune-libero_spatial" in command
        assert "--nodes=2" in command and command.endswith("--data-dir /d --optim.lr 1e-5")
    code, _, err = _run_cli(["sweep", "*-pretrain-oxe7", "--sizes", "7b", "--root", str(tmp_path), "--dry-run"],
                            capsys)
    assert code == 2 and "unknown size(s) ['7b']" in err
    code, _, err = _run_cli(["sweep", "{size}-finetune-libero_spatial", "--root", str(tmp_path), "--dry-run", "--",
                             "--optim.lr", "-1"], capsys)
    assert code != 0 and "optim.lr" in err


def test_building_every_command_group_imports_no_jax():
    import subprocess
    import sys

    code = ("import sys, motionvla_jax.cli as c; c.build_parser(); "
            "print(sorted(m for m in ('jax', 'flax', 'torch', 'tensorflow', 'transformers') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "[]", out.stdout + out.stderr
