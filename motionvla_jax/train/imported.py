"""An imported VLA (a Prismatic, MiniVLA or OpenVLA checkpoint) written as a step-0 training run, and read back.

Why: ``train --init.kind checkpoint``, ``serve``, ``analyze`` and ``eval`` all read training workdirs
(``WORKDIR/checkpoints/STEP/{params,assets}`` + ``config.json``), so an imported model written in that layout feeds
them unchanged. The run's ``TrainConfig`` carries the imported ``VLAConfig``; its data section names the datasets
whose statistics came with the checkpoint (a MiniVLA run's ``dataset_statistics.json``, OpenVLA's ``norm_stats``)
and the prompt stage the model was trained on (MiniVLA / OpenVLA answer the question with 7 action tokens and no
motion turn: ``action_only``). Only ``params`` and ``assets`` are written: there is no optimizer state to resume.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from motionvla_jax.data.pipeline_config import PipelineConfig
from motionvla_jax.models.vla import VLAConfig
from motionvla_jax.train.config import TrainConfig

IMPORT_STEP = 0


def imported_config(model: VLAConfig, *, name: str, datasets: tuple[str, ...], stage: str) -> TrainConfig:
    """The ``TrainConfig`` an imported model is saved under (one step, batch 1: it is a base, not a run to resume)."""
    from motionvla_jax.train.presets import SEQ_LEN

    data = PipelineConfig(datasets=datasets, data_dir="", stage=stage, seq_len=SEQ_LEN,
                          image_size=model.dino.image_size)
    return TrainConfig(name=name, model=model, data=data, steps=1, batch_size=1)


def write_run(out: str, config: TrainConfig, state: Any, statistics: Mapping[str, Any]) -> Path:
    """``out/checkpoints/0/{params,assets}`` and ``out/config.json``; ``out`` must not hold checkpoints yet."""
    import orbax.checkpoint as ocp
    from flax import nnx

    from motionvla_jax import atomic
    from motionvla_jax.train import checkpoint as ckpt
    from motionvla_jax.train.loop import tokenizer_facts

    workdir = Path(out).absolute()
    if ckpt.checkpoint_dir(workdir).is_dir() and any(ckpt.checkpoint_dir(workdir).iterdir()):
        raise FileExistsError(f"{ckpt.checkpoint_dir(workdir)} already holds checkpoints; choose an empty --out")
    try:
        workdir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise atomic.output_error(workdir, err) from None
    assets = ckpt.assets_dict(config, statistics, tokenizer_facts(config))
    with ckpt.manager(workdir, keep=1, async_save=False) as mgr:
        items = {ckpt.PARAMS: ocp.args.StandardSave(nnx.to_pure_dict(state)), ckpt.ASSETS: ocp.args.JsonSave(assets)}
        mgr.save(IMPORT_STEP, args=ocp.args.Composite(**items), force=True)
        mgr.wait_until_finished()
    atomic.write_text(workdir / "config.json", json.dumps(config.to_dict(), indent=2) + "\n")
    return workdir
