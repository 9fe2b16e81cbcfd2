"""The one registry of named training runs: model size x stage x data mixture, with the paper's hyperparameters.

Names are ``{size}-{stage}-{mixture}``: sizes ``tiny`` (runs the real code path on a CPU), ``0.5b``, ``1.5b``, ``3b``;
stages ``pretrain`` (motion-only, stage 1), ``finetune`` (motion + action, stage 2) and ``action_only`` (the paper's
"w/o motion" arm); mixtures ``oxe7`` (stage 1 only) and the four LIBERO suites and ``bridge`` (stage 2 only), as the
paper uses them. ``{size}-pretrain-oxe7-rawmotion`` pretrains on the fixed-threshold baseline's labels tuned per dataset (the paper's
"raw motion" ablation row). The "from scratch" arm is a finetune preset with ``init.kind=random`` (the default);
stage 2 after stage 1 sets ``--init.kind checkpoint --init.checkpoint STAGE1_WORKDIR``. Every finetune preset has a
``-lora`` twin (``{size}-finetune-{mixture}-lora``): LoRA adapters on the LLM's attention and MLP projections over a
frozen base stored in bf16, with OpenVLA's LoRA recipe (rank 32, alpha 16, no dropout, lr 5e-4).

Paper (Implementation Details): global batch 2048 for pretraining and 512 for finetuning, lr 2e-5, 224 px images.
AdamW and clipping at 1.0 follow OpenVLA; the step counts are this project's choice (the paper gives none).
"""

from __future__ import annotations

import dataclasses
import fnmatch

from motionvla_jax.data.pipeline_config import MotionLabeler, PipelineConfig
from motionvla_jax.models.vla import VLAConfig
from motionvla_jax.train.config import (CheckpointConfig, EvalConfig, LogConfig, LoraConfig, MeshConfig, OptimConfig,
                                        TrainConfigError,
                                        TrainConfig)

# The paper's stage-1 mixture: 7 OXE subsets with end-effector actions (furniture_bench and jaco_play named in the
# paper, the other five from OpenVLA's EEF-action set); ~12k trajectories. LIBERO and Bridge are held out of it.
MIXTURES: dict[str, tuple[str, ...]] = {
    "oxe7": (
        "furniture_bench_dataset_converted_externally_to_rlds",
        "jaco_play",
        "taco_play",
        "viola",
        "berkeley_autolab_ur5",
        "stanford_hydra_dataset_converted_externally_to_rlds",
        "austin_sailor_dataset_converted_externally_to_rlds",
    ),
    "libero_spatial": ("libero_spatial_no_noops",),
    "libero_object": ("libero_object_no_noops",),
    "libero_goal": ("libero_goal_no_noops",),
    "libero_10": ("libero_10_no_noops",),
    "bridge": ("bridge_orig",),
}
SIZES = ("tiny", "0.5b", "1.5b", "3b")
STAGE_MIXTURES = {
    "pretrain": ("oxe7",),
    "finetune": ("libero_spatial", "libero_object", "libero_goal", "libero_10", "bridge"),
    "action_only": ("libero_spatial", "libero_object", "libero_goal", "libero_10", "bridge"),
}
SEQ_LEN = 112  # system + user + motion + assistant turns of the longest instructions fit with room to spare


def tiny_model() -> VLAConfig:
    """The tiny VLA on the real Qwen2.5 vocabulary (the real tokenizer's ids), tiny ViTs at 28 px."""
    base = VLAConfig.preset("tiny")
    return base.replace(llm=base.llm.replace(vocab=151936), action_begin=151665)


def _model(size: str) -> VLAConfig:
    if size == "tiny":
        return tiny_model()
    # bf16 compute on fp32 master weights, every decoder layer rematerialized: the paper's batch fits by accumulation.
    return VLAConfig.preset(size).with_precision(dtype="bfloat16", param_dtype="float32", remat="full")


def _build(size: str, stage: str, mixture: str, *, raw_motion: bool = False) -> TrainConfig:
    tiny = size == "tiny"
    model = _model(size)
    # "raw motion": the ECoT-style fixed-threshold labeler, its threshold tuned per dataset as the paper did: 0.5 x
    # each dataset's largest x/y/z half-range of the labeler input (the median of the best per-source values on the
    # physical benchmark, docs/motion.md).
    labelers = tuple((name, MotionLabeler(method="fixed", fixed_relative_threshold=0.5))
                     for name in MIXTURES[mixture]) if raw_motion else ()
    data = PipelineConfig(
        datasets=MIXTURES[mixture], data_dir="", stage=stage, seq_len=SEQ_LEN, image_size=model.dino.image_size,
        motion_labelers=labelers, log_every_s=600.0 if tiny else 60.0,
        # OpenVLA's 256k-frame shuffle buffer, as a frame budget for the block shuffle (benchmarks/data_mixing.py)
        shuffle_frames=None if tiny else 256_000,
    )
    pretrain = stage == "pretrain"
    name = f"{size}-{stage}-{mixture}" + ("-rawmotion" if raw_motion else "")
    if tiny:
        return TrainConfig(
            name=name, model=model, data=data, steps=20, batch_size=8, max_targets=32,
            optim=OptimConfig(lr=1e-2, warmup_steps=1, clip_norm=1.0),
            mesh=MeshConfig(data=1, fsdp=-1, model=1),
            checkpoint=CheckpointConfig(every=10, keep=2), log=LogConfig(every=1), eval=EvalConfig(every=0),
        )
    return TrainConfig(
        name=name, model=model, data=data,
        steps=50_000 if pretrain else 30_000,
        batch_size=2048 if pretrain else 512,
        micro_batch_per_device=16 if size != "3b" else 8,
        optim=OptimConfig(lr=2e-5, warmup_steps=500 if pretrain else 0, clip_norm=1.0),
        mesh=MeshConfig(data=1, fsdp=-1, model=1),
        checkpoint=CheckpointConfig(every=2000, keep=3), log=LogConfig(every=10), eval=EvalConfig(every=0),
    )


# OpenVLA's LoRA finetuning (rank 32, alpha min(rank, 16), dropout 0, lr 5e-4, all linear layers of the LLM here);
# the tiny model keeps its own lr and takes rank 4 (its k/v projections are 32 wide).
LORA = LoraConfig(enabled=True, rank=32, alpha=16.0, dropout=0.0)
LORA_LR = 5e-4


def _lora(config: TrainConfig, size: str) -> TrainConfig:
    """The ``-lora`` twin of a finetune preset: only adapters train; the frozen base is stored in bf16 (the tiny
    model stays float32, the CPU tests' precision)."""
    if size == "tiny":
        return config.replace(name=f"{config.name}-lora", lora=dataclasses.replace(LORA, rank=4, alpha=8.0))
    model = config.model.with_precision(dtype="bfloat16", param_dtype="bfloat16", remat="full")
    return config.replace(name=f"{config.name}-lora", model=model, lora=LORA,
                          optim=dataclasses.replace(config.optim, lr=LORA_LR))


# The VLM stage before the VLA (Prismatic's two-stage recipe, prism-dinosiglip-224px, which MiniVLA's Qwen2.5 VLM
# follows): `align` trains the projector alone on the caption set (LLaVA's blip_laion_cc_sbu_558k: 1 epoch, batch
# 256, lr 1e-3), `finetune` the projector and the LLM on llava_v1_5_mix665k (1 epoch, batch 128, lr 2e-5); both
# AdamW, warmup 3% then cosine, clipping 1.0, the towers frozen, text up to 2048 tokens. A VLA preset starts from the
# result with --init.kind checkpoint --init.checkpoint VLM_WORKDIR (or from an imported Prismatic VLM).
VLM_STAGES = {  # stage -> (conversation file, examples, batch, lr, frozen parameter paths besides the towers)
    "align": ("blip_laion_cc_sbu_558k.json", 558_128, 256, 1e-3, (r"^llm\.",)),
    "finetune": ("llava_v1_5_mix665k.json", 665_298, 128, 2e-5, ()),
}
VLM_SEQ_LEN = 2048


def _vlm(size: str, stage: str) -> TrainConfig:
    """``{size}-vlm-{stage}``: one epoch of the stage's LLaVA file; the tiny one runs the same path on a CPU."""
    from motionvla_jax.data.conversation_config import ConversationConfig

    annotations, examples, batch, lr, frozen = VLM_STAGES[stage]
    tiny = size == "tiny"
    model = _model(size).replace(freeze="vision")  # towers frozen in both stages, as Prismatic's freeze_backbones
    data = PipelineConfig(datasets=(annotations.removesuffix(".json"),), data_dir="", stage="action_only",
                          seq_len=96 if tiny else VLM_SEQ_LEN, image_size=model.dino.image_size, augment=False,
                          log_every_s=600.0 if tiny else 60.0)
    steps = 20 if tiny else -(-examples // batch)
    common = dict(name=f"{size}-vlm-{stage}", model=model, data=data, vlm=ConversationConfig(annotations=annotations),
                  mesh=MeshConfig(data=1, fsdp=-1, model=1))
    if tiny:
        return TrainConfig(**common, steps=steps, batch_size=8, max_targets=48,
                           optim=OptimConfig(lr=1e-2 if stage == "align" else 3e-3, warmup_steps=1, freeze=frozen),
                           checkpoint=CheckpointConfig(every=10, keep=2), log=LogConfig(every=1), eval=EvalConfig())
    return TrainConfig(**common, steps=steps, batch_size=batch, max_targets=1536,
                       micro_batch_per_device=8 if size != "3b" else 4,
                       optim=OptimConfig(lr=lr, schedule="cosine", warmup_steps=max(1, round(0.03 * steps)),
                                         clip_norm=1.0, freeze=frozen),
                       checkpoint=CheckpointConfig(every=1000, keep=3), log=LogConfig(every=10), eval=EvalConfig())


def _registry() -> dict[str, TrainConfig]:
    configs: dict[str, TrainConfig] = {}
    for size in SIZES:
        for stage, mixtures in STAGE_MIXTURES.items():
            for mixture in mixtures:
                config = _build(size, stage, mixture)
                configs[config.name] = config
                if stage == "finetune":
                    twin = _lora(config, size)
                    configs[twin.name] = twin
        raw = _build(size, "pretrain", "oxe7", raw_motion=True)
        configs[raw.name] = raw
        for stage in VLM_STAGES:
            vlm = _vlm(size, stage)
            configs[vlm.name] = vlm
    return configs


_CONFIGS: dict[str, TrainConfig] = _registry()


def names() -> list[str]:
    return sorted(_CONFIGS)


def get(name: str) -> TrainConfig:
    """The named preset; an unknown name is one line listing near matches."""
    if name not in _CONFIGS:
        import difflib

        close = difflib.get_close_matches(name, _CONFIGS, n=4, cutoff=0.5)
        hint = f"; did you mean {', '.join(close)}?" if close else f"; `motionvla train --list` shows all {len(_CONFIGS)}"
        raise TrainConfigError(f"unknown training preset {name!r}{hint}")
    return _CONFIGS[name]


def matching(pattern: str) -> list[str]:
    """Preset names matching a shell pattern (``*-finetune-libero_spatial``) or containing ``{size}``."""
    if "{size}" in pattern:
        return [n for n in (pattern.format(size=s) for s in SIZES) if n in _CONFIGS]
    return [n for n in names() if fnmatch.fnmatchcase(n, pattern)]
