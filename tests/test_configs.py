"""configs/: every shipped run file equals what its registry resolves (so they cannot drift), and
`motionvla train --config FILE` / `motionvla experiment metaworld --config FILE` run a file like the preset it
came from, with the same overrides; a saved WORKDIR/config.json is a run file too."""

import importlib.util
import json
from pathlib import Path

import pytest

from motionvla_jax.cli import build_parser, main
from motionvla_jax.data import declared, registry
from motionvla_jax.experiment import config as experiment
from motionvla_jax.train import presets
from motionvla_jax.train.config import TrainConfig

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"


def _script():
    spec = importlib.util.spec_from_file_location("make_configs", ROOT / "scripts" / "make_configs.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_preset_has_its_file_and_every_file_is_a_preset():
    assert sorted(p.stem for p in (CONFIGS / "train").glob("*.json")) == presets.names()
    assert sorted(p.stem for p in (CONFIGS / "experiment").glob("*.json")) == sorted(
        f"metaworld-{mode}" for mode in experiment.PRESETS)
    for name in presets.names():
        saved = json.loads((CONFIGS / "train" / f"{name}.json").read_text())
        assert saved == presets.get(name).to_dict(), f"configs/train/{name}.json drifted: run scripts/make_configs.py"
        assert TrainConfig.read(CONFIGS / "train" / f"{name}.json") == presets.get(name)
    for mode, config in experiment.PRESETS.items():
        assert experiment.load(CONFIGS / "experiment" / f"metaworld-{mode}.json") == config
    assert _script().differences(CONFIGS) == []  # byte for byte, nothing extra


def test_the_check_names_a_stale_file(tmp_path):
    script = _script()
    assert script.main(["--out", str(tmp_path)]) == 0 and script.differences(tmp_path) == []
    stale = tmp_path / "train" / "tiny-pretrain-oxe7.json"
    stale.write_text(stale.read_text().replace('"steps": 20', '"steps": 21'))
    (tmp_path / "train" / "tiny-gone.json").write_text("{}")
    assert script.differences(tmp_path) == ["configs/train/tiny-gone.json: no preset defines it any more",
                                            "configs/train/tiny-pretrain-oxe7.json: differs from the registry"]


def _printed(argv, capsys):
    code = main(argv)
    out, err = capsys.readouterr()
    assert code == 0, err
    return json.loads(out)


def test_train_config_file_prints_the_same_config_as_the_preset_name(capsys):
    for path in sorted((CONFIGS / "train").glob("*.json")):
        by_file = _printed(["train", "--config", str(path), "--print-config"], capsys)
        assert by_file == _printed(["train", path.stem, "--print-config"], capsys), path.name
    overrides = ["--optim.lr", "3e-4", "--data-dir", "/d", "--mesh", "data=2,fsdp=-1", "--data.datasets", "viola"]
    path = CONFIGS / "train" / "tiny-pretrain-oxe7.json"
    assert _printed(["train", "--config", str(path), "--print-config", *overrides], capsys) == _printed(
        ["train", "tiny-pretrain-oxe7", "--print-config", *overrides], capsys)


def test_a_saved_workdir_config_reruns_with_overrides_and_a_bad_file_is_one_line(tmp_path, capsys):
    workdir = tmp_path / "run"
    workdir.mkdir()
    saved = presets.get("tiny-finetune-libero_goal").replace(name="my-run", steps=7)
    (workdir / "config.json").write_text(json.dumps(saved.to_dict(), indent=2))
    for where in (workdir, workdir / "config.json"):
        printed = _printed(["train", "--config", str(where), "--print-config", "--optim.lr", "1e-3"], capsys)
        assert printed == saved.replace(optim=saved.optim.__class__(**{**saved.optim.__dict__, "lr": 1e-3})).to_dict()
    bad = saved.to_dict()
    bad["optim"]["lrr"] = 1.0
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    for argv, message in (
        (["train", "--config", str(tmp_path / "bad.json"), "--print-config"],
         f"{tmp_path / 'bad.json'}: optim: unknown field(s) ['lrr']"),
        (["train", "--config", str(workdir), "--print-config", "--optim.lr", "-1"], "my-run: optim.lr: must be > 0"),
        (["train", "--config", str(workdir), "--print-config", "--stpes", "3"], "my-run: unknown flag --stpes; did you mean --steps?"),
        (["train", "tiny-pretrain-oxe7", "--config", str(workdir), "--print-config"], "not both"),
        (["train", "--print-config"], "name a preset"),
    ):
        code = main(argv)
        err = capsys.readouterr().err
        lines = [line for line in err.splitlines() if line.strip()]
        assert code == 2 and len(lines) == 1 and message in lines[0], (argv, err)


def test_experiment_config_file_runs_like_its_mode_with_the_same_flags(tmp_path):
    from motionvla_jax.experiment.cli import config_from_args

    parse = build_parser("experiment").parse_args
    for mode in experiment.PRESETS:
        path = CONFIGS / "experiment" / f"metaworld-{mode}.json"
        flags = ["--out", "/x", "--steps", "5", "--arms", "action_only"]
        by_file = config_from_args(parse(["experiment", "metaworld", "--config", str(path), *flags]))
        assert by_file == config_from_args(parse(["experiment", "metaworld", f"--{mode}", *flags]))
    bad = experiment.preset("ci").to_dict() | {"eval_episodes": 0}
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    with pytest.raises(experiment.ExperimentError, match="eval_episodes must be >= 1"):
        experiment.load(tmp_path / "bad.json")
    (tmp_path / "bad.json").write_text(json.dumps(bad | {"eval_episodes": 1, "arm": "x"}))
    with pytest.raises(experiment.ExperimentError, match=r"bad.json: config: unknown field\(s\) \['arm'\]"):
        experiment.load(tmp_path / "bad.json")


def test_example_dataset_declarations_are_known_through_the_search_path(monkeypatch):
    monkeypatch.setenv(declared.SEARCH_ENV, str(CONFIGS / "data"))
    for path in sorted((CONFIGS / "data").glob("*.json")):
        spec = registry.get(path.stem)
        assert spec == declared.load(path, expected_name=path.stem) and spec.name == path.stem
    formats = {json.loads(p.read_text())["format"] for p in (CONFIGS / "data").glob("*.json")}
    assert formats == {"rlds", "lerobot"}
