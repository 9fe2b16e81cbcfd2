"""Wrong data accepted silently, and crashes of the data and convert commands (docs/faults.md, issue 19 part A).

Each test builds the damage itself on a real fixture or a real (tiny, random) checkpoint: shards emptied, grown or
miscounted against ``dataset_info.json``, shard lengths that are no record counts, statistics with swapped or
non-finite bounds, NaN weights, a damaged orbax ``params/``, numeric flags and training settings that cannot work.
A CLI case asserts exit status 2, one error line naming the file (dataset, field, tensor, flag) and no traceback.
"""

import dataclasses
import json
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from test_faults import one_line_error, run_cli

from motionvla_jax import cli
from motionvla_jax.data import fixtures, normalize, sources, stats

NAME = "jaco_play"
VERSION = "0.1.0"


@pytest.fixture(scope="module")
def tf_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("tf")  # train: 2 shards holding 2 + 1 records; test: 1 shard of 1
    fixtures.write_fixture(NAME, root, num_episodes=3, seed=5, file_format="tfrecord", num_steps=(5, 6))
    return root


@pytest.fixture(scope="module")
def ar_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("ar")  # array_record: one shard per split (train 3, test 1)
    fixtures.write_fixture(NAME, root, num_episodes=3, seed=6, num_steps=(5, 6))
    return root


def _copy(root: Path, tmp_path: Path, tag: str) -> Path:
    shutil.copytree(root / NAME, tmp_path / tag / NAME)
    return tmp_path / tag / NAME / VERSION


def _edit_info(dataset: Path, edit) -> Path:
    path = dataset / "dataset_info.json"
    info = json.loads(path.read_text())
    edit(info)
    path.write_text(json.dumps(info))
    return path


def _train_shards(dataset: Path) -> list[Path]:
    return sorted(dataset.glob(f"{NAME}-train.*"))


# --- shards against dataset_info.json -------------------------------------------------------------------------

def test_a_shard_emptied_grown_or_miscounted_is_refused_naming_file_dataset_and_counts(tf_root, ar_root, tmp_path,
                                                                                       capsys):
    emptied = _copy(tf_root, tmp_path, "emptied")
    _train_shards(emptied)[1].write_bytes(b"")  # read as 2 + 0 episodes before: the statistics differed silently
    one_line_error(capsys, "data", "stats", NAME, "--data-dir", tmp_path / "emptied", "--no-cache",
                   names=(str(_train_shards(emptied)[1]), f"dataset '{NAME}'", "holds 0 records", "says 1",
                          "shardLengths[1]"))
    one_line_error(capsys, "data", "convert", NAME, "--data-dir", tmp_path / "emptied", "--out-dir",
                   tmp_path / "out", names=(str(_train_shards(emptied)[1]), "holds 0 records"))
    assert not (tmp_path / "out" / NAME / VERSION).exists()

    grown = _copy(tf_root, tmp_path, "grown")
    second = _train_shards(grown)[1]
    second.write_bytes(second.read_bytes() * 2)  # its one record twice: one record more than listed
    with pytest.raises(sources.DatasetMetadataError, match=rf"{second}: dataset '{NAME}' split 'train': the shard "
                                                           r"holds 2 records, .*dataset_info.json says 1"):
        sources.EpisodeSource(grown, "all")

    miscounted = _copy(tf_root, tmp_path, "miscounted")  # the lengths' sum is right, their split is not
    _edit_info(miscounted, lambda info: info["splits"][0].update(shardLengths=["1", "2"]))
    with pytest.raises(sources.DatasetMetadataError, match=r"holds 2 records, .* says 1 \(shardLengths\[0\]\)"):
        sources.StandardSource(NAME, tmp_path / "miscounted", "train")

    fewer = _copy(tf_root, tmp_path, "fewer")  # one shard listed, two written: the shard name is not there
    _edit_info(fewer, lambda info: info["splits"][0].update(shardLengths=["3"]))
    with pytest.raises(sources.DatasetMetadataError, match=rf"-00000-of-00001: missing: dataset '{NAME}'"):
        sources.EpisodeSource(fewer, "train")

    for tag, lengths, found in (("ar_more", ["2"], 3), ("ar_less", ["4"], 3)):
        dataset = _copy(ar_root, tmp_path, tag)
        _edit_info(dataset, lambda info, lengths=lengths: info["splits"][0].update(shardLengths=lengths))
        with pytest.raises(sources.DatasetMetadataError, match=rf"{_train_shards(dataset)[0]}: dataset '{NAME}' "
                                                               rf"split 'train': the shard holds {found} records"):
            sources.EpisodeSource(dataset, "train")
    emptied_ar = _copy(ar_root, tmp_path, "ar_emptied")
    _train_shards(emptied_ar)[0].write_bytes(b"")
    with pytest.raises(sources.DatasetMetadataError, match=r"holds 0 records, .* says 3"):
        sources.EpisodeSource(emptied_ar, "train")
    # The clean datasets still open, with every record.
    assert len(sources.EpisodeSource(tf_root / NAME / VERSION, "all")) == 4
    assert len(sources.EpisodeSource(ar_root / NAME / VERSION, "all")) == 4


@pytest.mark.parametrize("lengths", [["-3"], ["abc"], ["2.5"], ["99999999999999999999"], [True], [None], [], None],
                         ids=["negative", "text", "fraction", "overflow", "bool", "null", "empty", "missing"])
def test_shard_lengths_that_are_no_record_counts_name_the_file_and_dataset(ar_root, tmp_path, lengths):
    dataset = _copy(ar_root, tmp_path, "lengths")
    info = _edit_info(dataset, lambda i: i["splits"][0].update(shardLengths=lengths) if lengths is not None
                      else i["splits"][0].pop("shardLengths"))
    with pytest.raises(sources.DatasetMetadataError, match=rf"{info}: dataset '{NAME}' split 'train': "
                                                           r"(shardLengths\[0\] is .*not a record count|"
                                                           r"'shardLengths' must be a non-empty list)"):
        sources.EpisodeSource(dataset, "train")


def test_a_negative_shard_length_is_one_line_in_the_cli(ar_root, tmp_path, capsys):
    dataset = _copy(ar_root, tmp_path, "negative")
    info = _edit_info(dataset, lambda i: i["splits"][0].update(shardLengths=["-3"]))
    one_line_error(capsys, "data", "stats", NAME, "--data-dir", tmp_path / "negative", "--no-cache",
                   names=(str(info), f"dataset '{NAME}'", "shardLengths[0]", '"-3"'))


# --- statistics ----------------------------------------------------------------------------------------------

def _entry():
    q01, q99 = [-0.5] * 6 + [0.0], [0.5] * 6 + [1.0]
    return {"action": {"q01": q01, "q99": q99, "min": [-1.0] * 6 + [0.0], "max": [1.0] * 7,
                       "mean": [0.0] * 7, "std": [0.1] * 7, "mask": [True] * 6 + [False]},
            "state": {"q01": [-1.0] * 8, "q99": [1.0] * 8, "min": [-2.0] * 8, "max": [2.0] * 8}}


def _damaged(part, key, change):
    entry = _entry()
    change(entry[part], key)
    return entry


def _set(dim, value):
    def change(part, key):
        part[key][dim] = value
    return change


STATISTICS_DAMAGE = {
    "q01 > q99": (_damaged("action", "q01", _set(3, 0.9)), r"field 'action.q01': dimension 3: q01 0.9 > q99 0.5"),
    "min > max": (_damaged("action", "min", _set(0, 2.0)), r"field 'action.min': dimension 0: min 2 > max 1"),
    "NaN": (_damaged("action", "q99", _set(2, math.nan)), r"field 'action.q99' holds a non-finite"),
    "inf": (_damaged("action", "max", _set(1, math.inf)), r"field 'action.max' holds a non-finite"),
    "6 dims": (_damaged("action", "q01", lambda p, k: [p[f].pop() for f in p]),
               r"field 'action': 6 dimensions, the actions have 7"),
    "short q99": (_damaged("action", "q99", lambda p, k: p[k].pop()), r"field 'action': .*one value per dimension"),
    "no mask": (_damaged("action", "mask", lambda p, k: p.pop(k)), r"action statistics lack 'mask'"),
    "negative std": (_damaged("action", "std", _set(4, -0.1)), r"field 'action.std': dimension 4: negative"),
    "state q01 > q99": (_damaged("state", "q01", _set(7, 3.0)), r"field 'state.q01': dimension 7: q01 3 > q99 1"),
    "state not an object": ({**_entry(), "state": [1, 2]}, r"field 'state' must be an object"),
    "state without max": (_damaged("state", "max", lambda p, k: p.pop(k)), r"state statistics lack 'max'"),
}


@pytest.mark.parametrize("case", list(STATISTICS_DAMAGE))
def test_damaged_statistics_are_refused_naming_file_dataset_and_field(tmp_path, case):
    entry, message = STATISTICS_DAMAGE[case]
    path = tmp_path / "dataset_statistics.json"
    path.write_text(json.dumps({NAME: entry}))  # NaN / Infinity as Python's json writes them
    with pytest.raises(ValueError, match=rf"{path}: dataset '{NAME}' {message}"):
        stats.load_dataset_statistics(path)
    assert stats.load_dataset_statistics(_write(tmp_path / "good.json", {NAME: _entry()}))[NAME] == _entry()


def _write(path: Path, content) -> Path:
    path.write_text(json.dumps(content))
    return path


def test_swapped_bounds_are_refused_by_inspect_and_never_normalized_with(ar_root, tmp_path, capsys):
    bad = _write(tmp_path / "swapped.json", {NAME: STATISTICS_DAMAGE["q01 > q99"][0]})
    one_line_error(capsys, "data", "inspect", NAME, "--data-dir", ar_root, "--statistics", bad, "--out-dir",
                   tmp_path / "inspect", names=(str(bad), f"dataset '{NAME}'", "'action.q01'", "q01 0.9 > q99 0.5"))
    # Statistics from elsewhere (a checkpoint's assets, a caller's dict) are refused where they are used.
    action = STATISTICS_DAMAGE["q01 > q99"][0]["action"]
    with pytest.raises(ValueError, match=r"damaged in dimension 3: q01 0.9, q99 0.5"):
        normalize.normalize_actions(np.zeros(7, np.float32), action)
    with pytest.raises(ValueError, match=r"damaged in dimension 1"):
        normalize.unnormalize_actions(np.zeros(7, np.float32), {**_entry()["action"], "q99": [0.5, math.nan] + [1] * 5})


def test_state_statistics_of_another_width_name_dataset_episode_step_and_field(tmp_path):
    from motionvla_jax.data import errors, pipeline

    libero = "libero_spatial_no_noops"  # records an 8-value proprio state
    fixtures.write_fixture(libero, tmp_path, num_episodes=1, seed=2, num_steps=(5, 5))
    entry = {**_entry(), "state": {k: v[:6] for k, v in _entry()["state"].items()}}
    path = _write(tmp_path / "six.json", {libero: entry})
    config = pipeline.PipelineConfig(datasets=(libero,), data_dir=str(tmp_path), stage="finetune", image_size=28,
                                     seq_len=112, batch_size=1, augment=False, shuffle=False, state=True,
                                     strict=True, statistics_path=str(path))
    with pytest.raises(errors.ShapeError, match=rf"dataset '{libero}', episode 0, step 0, field 'proprio': the "
                                                r"proprio vector has 8 values, the dataset's 'state' statistics 6"):
        next(iter(pipeline.build_pipeline(config, process_index=0, process_count=1)))


def test_a_cache_with_swapped_bounds_is_recomputed_not_used(ar_root, tmp_path, capsys):
    dataset = _copy(ar_root, tmp_path, "cache")
    assert run_cli(capsys, "data", "stats", NAME, "--data-dir", tmp_path / "cache")[0] == 0
    cache = next(dataset.glob("dataset_statistics_*.json"))
    good = json.loads(cache.read_text())
    swapped = json.loads(cache.read_text())
    swapped["action"]["q01"], swapped["action"]["q99"] = good["action"]["q99"], good["action"]["q01"]
    cache.write_text(json.dumps(swapped))
    code, out, err = run_cli(capsys, "data", "stats", NAME, "--data-dir", tmp_path / "cache")
    assert code == 0 and "damaged cache" in err and "'action.q01'" in err
    assert json.loads(out)[NAME] == good


def test_a_shard_rewritten_in_place_gets_fresh_statistics_not_the_cached_ones(ar_root, tmp_path, capsys):
    dataset = _copy(ar_root, tmp_path, "rewritten")
    code, out, _ = run_cli(capsys, "data", "stats", NAME, "--data-dir", tmp_path / "rewritten")
    before = json.loads(out)[NAME]
    other = tmp_path / "other"  # the same count of episodes with other content, under the same metadata
    fixtures.write_fixture(NAME, other, num_episodes=3, seed=99, num_steps=(5, 6))
    shard = _train_shards(dataset)[0]
    shutil.copyfile(_train_shards(other / NAME / VERSION)[0], shard)
    code, out, err = run_cli(capsys, "data", "stats", NAME, "--data-dir", tmp_path / "rewritten")
    after = json.loads(out)[NAME]
    assert code == 0 and "cached" not in err and after["action"]["q99"] != before["action"]["q99"]
    code, out, err = run_cli(capsys, "data", "stats", NAME, "--data-dir", tmp_path / "rewritten")
    assert "cached" in err and json.loads(out)[NAME] == after  # unchanged files: the cache serves again


# --- checkpoints: NaN weights, damaged params ----------------------------------------------------------------

TINY = dict(hidden=16, layers=1, heads=2, kv_heads=1, head_dim=8, mlp=24, vocab=64)


@pytest.fixture(scope="module")
def hf_dir(tmp_path_factory):
    """A tiny random Qwen2 in the HF layout (config.json + model.safetensors), written by our own exporter."""
    from flax import nnx

    from motionvla_jax.convert.qwen2 import export_hf
    from motionvla_jax.models.qwen2 import Qwen2, QwenConfig

    cfg = QwenConfig(**TINY)
    path = tmp_path_factory.mktemp("hf") / "qwen"
    export_hf(cfg, nnx.state(Qwen2(cfg, rngs=nnx.Rngs(0)), nnx.Param), path)
    return path


@pytest.fixture(scope="module")
def converted(hf_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("converted") / "ckpt"
    assert cli.main(["convert", "import-hf", str(hf_dir), "--out", str(out)]) == 0
    return out


def _with_tensor(hf_dir: Path, dst: Path, name: str, index: tuple, value: float) -> Path:
    from safetensors.numpy import load_file, save_file

    tensors = load_file(str(hf_dir / "model.safetensors"))
    tensors[name] = tensors[name].copy()
    tensors[name][index] = value
    shutil.copytree(hf_dir, dst)
    save_file(tensors, str(dst / "model.safetensors"), metadata={"format": "pt"})
    return dst


@pytest.mark.parametrize("value", [math.nan, -math.inf], ids=["nan", "inf"])
def test_import_hf_refuses_non_finite_weights_naming_tensor_and_file(hf_dir, tmp_path, capsys, value):
    bad = _with_tensor(hf_dir, tmp_path / "bad", "model.layers.0.mlp.up_proj.weight", (3, 2), value)
    one_line_error(capsys, "convert", "import-hf", bad, "--out", tmp_path / "out",
                   names=(str(bad / "model.safetensors"), "'model.layers.0.mlp.up_proj.weight'", "1 NaN/inf",
                          "index (3, 2)"))
    assert not (tmp_path / "out" / "model_config.json").exists()


def test_a_cast_that_overflows_is_refused_too(hf_dir, tmp_path):
    from motionvla_jax.convert import qwen2
    from motionvla_jax.convert.mapping import NonFiniteTensorError

    big = _with_tensor(hf_dir, tmp_path / "big", "model.norm.weight", (5,), 1e5)  # finite in float32, not in float16
    with pytest.raises(NonFiniteTensorError, match=r"'model.norm.weight' holds 1 NaN/inf .* after the cast to "
                                                    r"float16"):
        qwen2.import_hf(big, param_dtype="float16")


def test_export_hf_refuses_non_finite_params_naming_the_parameter(converted, tmp_path, capsys):
    from flax import nnx

    from motionvla_jax.convert import load_converted, save_converted
    from motionvla_jax.convert.qwen2 import QwenConfig, abstract_state

    cfg = QwenConfig(**TINY)
    _, _, state = load_converted(converted, abstract_state(cfg))
    values = nnx.to_pure_dict(state)
    values["final_norm"]["scale"] = np.asarray(values["final_norm"]["scale"]).copy()
    values["final_norm"]["scale"][1] = np.nan
    nnx.replace_by_pure_dict(state, values)
    save_converted(tmp_path / "nan", "qwen2", cfg, state)
    one_line_error(capsys, "convert", "export-hf", tmp_path / "nan", "--out", tmp_path / "out",
                   names=(str(tmp_path / "nan" / "params"), "parameter 'final_norm.scale'", "NaN/inf"))
    assert not (tmp_path / "out" / "config.json").exists()


@pytest.mark.parametrize("number", ["NaN", "Infinity", "-Infinity", "1e999"])
def test_non_finite_numbers_in_model_configs_are_refused_naming_the_file(hf_dir, converted, tmp_path, capsys,
                                                                         number):
    bad_hf = tmp_path / "hf"
    shutil.copytree(hf_dir, bad_hf)
    text = (bad_hf / "config.json").read_text()
    (bad_hf / "config.json").write_text(re.sub(r'"rope_theta": [0-9.e+]+', f'"rope_theta": {number}', text))
    one_line_error(capsys, "convert", "import-hf", bad_hf, "--out", tmp_path / "out",
                   names=(str(bad_hf / "config.json"), f"holds {number}, not a finite number"))
    ckpt = tmp_path / "ckpt"
    shutil.copytree(converted, ckpt)
    meta = ckpt / "model_config.json"
    meta.write_text(re.sub(r'"eps": [0-9.e+-]+', f'"eps": {number}', meta.read_text()))
    one_line_error(capsys, "convert", "export-hf", ckpt, "--out", tmp_path / "exported",
                   names=(str(meta), f"holds {number}"))


def _damage(path: Path, how: str) -> None:
    if how == "truncate":
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    elif how == "empty":
        path.write_bytes(b"")
    else:
        path.unlink()


@pytest.mark.parametrize("file, how", [("_METADATA", "truncate"), ("_METADATA", "empty"), ("_METADATA", "delete"),
                                       ("manifest.ocdbt", "truncate"), ("d", "empty"), ("data", "truncate")])
def test_damaged_converted_params_are_one_line_naming_them(converted, tmp_path, capsys, file, how):
    ckpt = tmp_path / "ckpt"
    shutil.copytree(converted, ckpt)
    params = ckpt / "params"
    if file == "d":  # the array metadata tensorstore reads first
        target = next(p for p in (params / "d").iterdir())
    elif file == "data":  # the array data (the process's own ocdbt store)
        target = max((params / "ocdbt.process_0" / "d").iterdir(), key=lambda p: p.stat().st_size)
    else:
        target = params / file
    _damage(target, how)
    line = one_line_error(capsys, "convert", "export-hf", ckpt, "--out", tmp_path / "out",
                          names=(f"{params}: cannot restore the params",))
    assert "tensorstore_spec" not in line and len(line) < 600
    _, err = capsys.readouterr()
    assert "Event loop is closed" not in err


def test_a_missing_params_dir_is_named(converted, tmp_path, capsys):
    ckpt = tmp_path / "ckpt"
    shutil.copytree(converted, ckpt)
    shutil.rmtree(ckpt / "params")
    one_line_error(capsys, "convert", "export-hf", ckpt, "--out", tmp_path / "out",
                   names=(str(ckpt / "params"), "missing"))


# --- numeric flags and training settings ---------------------------------------------------------------------

FLAG_CASES = [
    (("convert", "export-hf", "CKPT", "--out", "OUT", "--max-shard-mb", "0"), "--max-shard-mb", "must be > 0"),
    (("convert", "export-hf", "CKPT", "--out", "OUT", "--max-shard-mb", "-1"), "--max-shard-mb", "must be > 0"),
    (("convert", "export-hf", "CKPT", "--out", "OUT", "--max-shard-mb", "inf"), "--max-shard-mb", "finite"),
    (("convert", "export-hf", "CKPT", "--out", "OUT", "--max-shard-mb", "nan"), "--max-shard-mb", "finite"),
    (("convert", "import-hf", "HF", "--out", "OUT", "--rows", "0"), "--rows", "must be >= 1"),
    (("convert", "import-hf", "HF", "--out", "OUT", "--action-tokens", "-1"), "--action-tokens", "must be >= 0"),
    (("convert", "import-hf", "HF", "--out", "OUT", "--image-size", "-224"), "--image-size", "must be >= 1"),
    (("convert", "verify", "HF", "--tol", "-1"), "--tol", "must be >= 0"),
    (("convert", "verify", "HF", "--tol", "nan"), "--tol", "finite"),
    (("data", "fixture", NAME, "--data-dir", "OUT", "--episodes", "0"), "--episodes", "must be >= 1"),
    (("data", "fixture", NAME, "--data-dir", "OUT", "--seed", "-1"), "--seed", "must be >= 0"),
    (("data", "inspect", NAME, "--data-dir", "OUT", "-n", "0"), "--num-samples", "must be >= 1"),
    (("data", "inspect", NAME, "--data-dir", "OUT", "--seq-len", "0"), "--seq-len", "must be >= 1"),
]


def test_numeric_flags_that_cannot_work_are_refused_by_the_parser(tmp_path, capsys):
    for argv, flag, reason in FLAG_CASES:
        argv = [str(tmp_path / a) if a in ("CKPT", "OUT", "HF") else a for a in argv]
        with pytest.raises(SystemExit) as exit_info:
            cli.main(argv)
        err = capsys.readouterr().err
        lines = [line for line in err.splitlines() if ": error: " in line]
        assert exit_info.value.code == 2 and len(lines) == 1, (argv, err)
        assert flag in lines[0] and reason in lines[0] and "Traceback" not in err, (argv, lines)
    assert not (tmp_path / "OUT").exists()  # refused before anything was written


def test_a_max_shard_size_below_one_tensor_still_writes_whole_tensors(converted, tmp_path, capsys):
    code, out, _ = run_cli(capsys, "convert", "export-hf", converted, "--out", tmp_path / "out", "--max-shard-mb",
                           "0.000001")
    assert code == 0 and "model.safetensors.index.json" in json.loads(out)["files"]
    from motionvla_jax.convert.safetensors_io import write_safetensors

    with pytest.raises(ValueError, match=r"max_shard_bytes must be > 0 or None, got 0"):
        write_safetensors({"w": np.ones(2, np.float32)}, tmp_path / "w", max_shard_bytes=0)


def test_non_finite_training_settings_are_refused_naming_the_field():
    from motionvla_jax.train import presets
    from motionvla_jax.train.config import TrainConfig, TrainConfigError

    base = presets.get("tiny-finetune-libero_spatial")
    cases = {"optim.lr": {"optim": dataclasses.replace(base.optim, lr=math.inf)},
             "optim.weight_decay": {"optim": dataclasses.replace(base.optim, weight_decay=math.inf)},
             "optim.clip_norm": {"optim": dataclasses.replace(base.optim, clip_norm=math.inf)},
             "optim.eps": {"optim": dataclasses.replace(base.optim, eps=math.inf)},
             "lora.alpha": {"lora": dataclasses.replace(base.lora, alpha=math.inf)},
             "data.weights[0]": {"data": dataclasses.replace(base.data, weights=(math.inf,) * len(base.data.datasets))},
             "data.log_every_s": {"data": dataclasses.replace(base.data, log_every_s=math.inf)},
             "data.augment_config.contrast[1]": {"data": dataclasses.replace(
                 base.data, augment_config=dataclasses.replace(base.data.augment_config, contrast=(0.8, math.inf)))}}
    for field, change in cases.items():
        with pytest.raises(TrainConfigError, match=rf"^{re.escape(field)}: must be a finite number, got inf"):
            base.replace(**change)
    saved = base.to_dict()
    saved["optim"]["lr"] = math.inf  # a config.json holding Infinity
    with pytest.raises(TrainConfigError, match=r"optim\.lr: must be a finite number"):
        TrainConfig.from_dict(json.loads(json.dumps(saved)), source="config.json")
    assert TrainConfig.from_dict(base.to_dict()) == base
