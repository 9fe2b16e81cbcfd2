"""The statistics-reuse switch (``init.reuse_statistics``): which base dataset's statistics a run takes, and one line
naming the field for every setting that cannot work. The end-to-end reuse (stored in the checkpoint, used by the
policy) runs in tests/test_train_lora.py, on that file's base run."""

import dataclasses

import pytest

from motionvla_jax.train import presets
from motionvla_jax.train.config import InitConfig, TrainConfigError

NAME = "tiny-finetune-libero_spatial"


def test_entries_map_this_runs_datasets_to_the_base_checkpoints():
    init = InitConfig(kind="checkpoint", checkpoint="base", reuse_statistics=("a", "b=bridge_orig"))
    assert init.statistics_sources(("a", "b", "c")) == {"a": "a", "b": "bridge_orig"}
    every = InitConfig(kind="checkpoint", checkpoint="base", reuse_statistics=("*",))
    assert every.statistics_sources(("a", "b")) == {"a": "a", "b": "b"}
    assert InitConfig().statistics_sources(("a",)) == {}


@pytest.mark.parametrize("init, message", [
    (dict(reuse_statistics=("libero_spatial_no_noops",)), "init.reuse_statistics: statistics come from a base "
                                                          "checkpoint: needs init.kind='checkpoint', got 'random'"),
    (dict(kind="checkpoint", checkpoint="base", reuse_statistics=("a=b=c",)),
     "init.reuse_statistics: entries are NAME, NAME=BASE_NAME or *, got 'a=b=c'"),
    (dict(kind="checkpoint", checkpoint="base", reuse_statistics=("a=",)),
     "init.reuse_statistics: entries are NAME, NAME=BASE_NAME or *, got 'a='"),
])
def test_bad_entries_are_one_line_naming_the_field(init, message):
    with pytest.raises(TrainConfigError) as err:
        InitConfig(**init)
    assert str(err.value) == message


def test_reuse_must_name_datasets_of_the_run_and_be_the_only_statistics_source():
    base = presets.get(NAME)
    init = InitConfig(kind="checkpoint", checkpoint="base", reuse_statistics=("bridge_orig",))
    with pytest.raises(TrainConfigError, match=r"^init\.reuse_statistics: \['bridge_orig'\] are not datasets of this "
                                               r"run \(data\.datasets: \['libero_spatial_no_noops'\]\)$"):
        base.replace(init=init)
    both = dataclasses.replace(init, reuse_statistics=("*",))
    with pytest.raises(TrainConfigError, match=r"^init\.reuse_statistics: conflicts with data\.statistics_path"):
        base.replace(init=both, data=dataclasses.replace(base.data, statistics_path="stats.json"))
    from motionvla_jax.train.cli import resolve

    config = resolve(NAME, ["--init.kind", "checkpoint", "--init.checkpoint", "base",
                            "--init.reuse-statistics", "libero_spatial_no_noops=libero_goal_no_noops"])
    assert config.init.statistics_sources(config.data.datasets) == {"libero_spatial_no_noops": "libero_goal_no_noops"}
