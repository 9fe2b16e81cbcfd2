"""`TrainConfig`: the one config type of a training run, composed of the model's and the data pipeline's configs.

Everything that decides what a run computes lives here, frozen and validated on construction, so a preset, a
command line override and a saved ``config.json`` are the same object. Checks that need the machine (device count,
process count) run in ``validate_runtime`` before anything is compiled; both raise ``TrainConfigError`` with the
dotted path of the field that is wrong.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
from typing import Any, Literal

from motionvla_jax.data.conversation_config import ConversationConfig
from motionvla_jax.data.pipeline_config import PipelineConfig
from motionvla_jax.models.vla import VLAConfig


class TrainConfigError(ValueError):
    """A training config value that cannot work; the message names the field by its dotted path."""


def _fail(field: str, message: str) -> None:
    raise TrainConfigError(f"{field}: {message}")


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    """AdamW with global-norm clipping and warmup then a constant or cosine learning rate (the paper: 2e-5)."""

    lr: float = 2e-5
    schedule: Literal["constant", "cosine"] = "constant"
    warmup_steps: int = 0
    min_lr_ratio: float = 0.0  # cosine: final lr = lr * min_lr_ratio
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8
    weight_decay: float = 0.0
    clip_norm: float | None = 1.0  # global gradient norm; None = no clipping
    # Regular expressions over dotted parameter paths (e.g. "vision\\.", "llm\\.embed_tokens"): matching parameters
    # get no gradient and no optimizer state. VLAConfig.freeze="vision" is the same for the vision towers.
    freeze: tuple[str, ...] = ()

    def __post_init__(self):
        if not self.lr > 0:
            _fail("optim.lr", f"must be > 0, got {self.lr}")
        if self.schedule not in ("constant", "cosine"):
            _fail("optim.schedule", f"must be 'constant' or 'cosine', got {self.schedule!r}")
        if self.warmup_steps < 0:
            _fail("optim.warmup_steps", f"must be >= 0, got {self.warmup_steps}")
        if not 0.0 <= self.min_lr_ratio <= 1.0:
            _fail("optim.min_lr_ratio", f"must be in [0, 1], got {self.min_lr_ratio}")
        for name in ("b1", "b2"):
            if not 0.0 <= getattr(self, name) < 1.0:
                _fail(f"optim.{name}", f"must be in [0, 1), got {getattr(self, name)}")
        if not self.eps > 0 or self.weight_decay < 0:
            _fail("optim.eps", f"eps must be > 0 and weight_decay >= 0, got {self.eps}, {self.weight_decay}")
        if self.clip_norm is not None and not self.clip_norm > 0:
            _fail("optim.clip_norm", f"must be > 0 or None, got {self.clip_norm}")
        object.__setattr__(self, "freeze", tuple(self.freeze))
        for pattern in self.freeze:
            try:
                re.compile(pattern)
            except re.error as err:
                _fail("optim.freeze", f"{pattern!r} is not a regular expression ({err})")


MESH_AXES = ("data", "fsdp", "model")


@dataclasses.dataclass(frozen=True)
class MeshConfig:
    """Device mesh sizes; one may be -1 (all devices the others leave). ``model`` is the tensor-parallel axis.

    The batch is split over ``data`` x ``fsdp``; parameters and optimizer state are sharded over ``fsdp`` (their
    embed dimension) and ``model`` (heads, mlp, vocab), following ``parallel.rules.DEFAULT_RULES``.
    """

    data: int = 1
    fsdp: int = -1
    model: int = 1

    def __post_init__(self):
        sizes = self.sizes
        if sum(s == -1 for s in sizes) > 1:
            _fail("mesh", f"at most one axis may be -1, got {self.describe()}")
        for name, size in zip(MESH_AXES, sizes):
            if size != -1 and size < 1:
                _fail(f"mesh.{name}", f"must be >= 1 or -1, got {size}")

    @property
    def sizes(self) -> tuple[int, int, int]:
        return (self.data, self.fsdp, self.model)

    def describe(self) -> str:
        return ",".join(f"{n}={s}" for n, s in zip(MESH_AXES, self.sizes))

    def resolve(self, num_devices: int) -> tuple[int, int, int]:
        """Concrete axis sizes for ``num_devices`` devices, or a ``TrainConfigError`` saying why not."""
        known = math.prod(s for s in self.sizes if s != -1)
        if -1 in self.sizes:
            if num_devices % known:
                _fail("mesh", f"{self.describe()} does not divide the {num_devices} devices")
            return tuple(num_devices // known if s == -1 else s for s in self.sizes)  # type: ignore[return-value]
        if known != num_devices:
            _fail("mesh", f"{self.describe()} needs {known} devices, but {num_devices} are available "
                          f"(use -1 on one axis to take all)")
        return self.sizes

    @classmethod
    def parse(cls, text: str) -> MeshConfig:
        """``"data=2,fsdp=2,tensor=2"`` (``tensor`` is another name for ``model``); unnamed axes are 1."""
        sizes = {"data": 1, "fsdp": 1, "model": 1}
        for part in filter(None, (p.strip() for p in text.split(","))):
            name, sep, value = part.partition("=")
            name = "model" if name.strip() == "tensor" else name.strip()
            if not sep or name not in sizes:
                _fail("mesh", f"expected axis=size with axes {MESH_AXES} (or tensor), got {part!r} in {text!r}")
            try:
                sizes[name] = int(value)
            except ValueError:
                _fail(f"mesh.{name}", f"size must be an integer, got {value!r}")
        return cls(**sizes)


@dataclasses.dataclass(frozen=True)
class CheckpointConfig:
    every: int = 1000  # steps between saves (the last step is always saved)
    keep: int = 3  # newest checkpoints kept
    async_save: bool = True  # write in the background while training goes on

    def __post_init__(self):
        if self.every < 1:
            _fail("checkpoint.every", f"must be >= 1, got {self.every}")
        if self.keep < 1:
            _fail("checkpoint.keep", f"must be >= 1, got {self.keep}")


@dataclasses.dataclass(frozen=True)
class LogConfig:
    every: int = 10  # steps between logged metrics (metrics.jsonl, TensorBoard, progress bar)
    tensorboard: bool = True
    progress: bool = True  # tqdm bar on process 0

    def __post_init__(self):
        if self.every < 1:
            _fail("log.every", f"must be >= 1, got {self.every}")


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Held-out evaluation every ``every`` steps (0 = never) on ``batches`` batches of ``split``, no augmentation."""

    every: int = 0
    split: str = "val"
    batches: int = 8

    def __post_init__(self):
        if self.every < 0:
            _fail("eval.every", f"must be >= 0, got {self.every}")
        if self.batches < 1:
            _fail("eval.batches", f"must be >= 1, got {self.batches}")
        if not self.split:
            _fail("eval.split", "must name a split")


INIT_KINDS = ("random", "hf", "checkpoint")


@dataclasses.dataclass(frozen=True)
class InitConfig:
    """Where the weights start: ``random`` (the "from scratch" arm), ``hf`` (imported Hugging Face directories;
    each part not given stays random) or ``checkpoint`` (params of an earlier run, e.g. stage 1 for stage 2; the
    optimizer starts fresh)."""

    kind: Literal["random", "hf", "checkpoint"] = "random"
    seed: int = 0
    llm_dir: str | None = None  # Qwen2.5 HF directory
    dino_dir: str | None = None  # DINOv2-with-registers HF directory
    siglip_dir: str | None = None  # SigLIP HF directory
    checkpoint: str | None = None  # a workdir (latest step) or a step directory WORKDIR/checkpoints/STEP
    # Dataset statistics taken from the base checkpoint's assets instead of computed (openpi's habit when the
    # embodiment is the same): "NAME" reuses the base's statistics of dataset NAME for NAME, "NAME=BASE" the base's
    # statistics of BASE for this run's NAME, "*" every dataset of this run by its own name. kind='checkpoint' only.
    reuse_statistics: tuple[str, ...] = ()

    def __post_init__(self):
        if self.kind not in INIT_KINDS:
            _fail("init.kind", f"must be one of {INIT_KINDS}, got {self.kind!r}")
        if self.kind == "hf" and not (self.llm_dir or self.dino_dir or self.siglip_dir):
            _fail("init", "kind='hf' needs at least one of init.llm_dir, init.dino_dir, init.siglip_dir")
        if self.kind == "checkpoint" and not self.checkpoint:
            _fail("init.checkpoint", "kind='checkpoint' needs the path of the run to start from")
        if not 0 <= self.seed < 2**31:
            _fail("init.seed", f"must be in [0, 2**31), got {self.seed}")
        object.__setattr__(self, "reuse_statistics", tuple(self.reuse_statistics))
        if self.reuse_statistics and self.kind != "checkpoint":
            _fail("init.reuse_statistics", f"statistics come from a base checkpoint: needs init.kind='checkpoint', "
                                           f"got {self.kind!r}")
        for entry in self.reuse_statistics:
            names = entry.split("=") if isinstance(entry, str) else []
            if len(names) not in (1, 2) or not all(n.strip() for n in names) or (len(names) == 2 and "*" in names):
                _fail("init.reuse_statistics", f"entries are NAME, NAME=BASE_NAME or *, got {entry!r}")

    def statistics_sources(self, datasets: tuple[str, ...]) -> dict[str, str]:
        """``{dataset of this run: dataset of the base checkpoint}`` whose statistics are reused."""
        out: dict[str, str] = {}
        for entry in self.reuse_statistics:
            if entry.strip() == "*":
                out.update({name: name for name in datasets})
            else:
                name, _, base = entry.partition("=")
                out[name.strip()] = base.strip() or name.strip()
        return out


@dataclasses.dataclass(frozen=True)
class LoraConfig:
    """LoRA adapters (``models.lora``, Flax NNX's ``nnx.LoRA``) on the LLM's attention and MLP projections and,
    with ``projector`` in ``modules``, the vision projector. With ``enabled`` only the adapters train (and have
    optimizer state); everything else is frozen and may be stored in bf16 (``model.*.param_dtype``)."""

    enabled: bool = False
    rank: int = 16
    alpha: float = 16.0  # the adapter output is scaled by alpha / rank
    dropout: float = 0.0  # on the adapter input, train steps only
    modules: tuple[str, ...] = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")
    param_dtype: str = "float32"  # the adapters' own dtype (and their AdamW moments')

    def __post_init__(self):
        from motionvla_jax.models.config_base import DTYPES
        from motionvla_jax.models.lora import MODULES

        if not isinstance(self.enabled, bool):
            _fail("lora.enabled", f"must be true or false, got {self.enabled!r}")
        if isinstance(self.rank, bool) or not isinstance(self.rank, int) or self.rank < 1:
            _fail("lora.rank", f"must be an integer >= 1, got {self.rank!r}")
        if not self.alpha > 0:
            _fail("lora.alpha", f"must be > 0, got {self.alpha}")
        if not 0.0 <= self.dropout < 1.0:
            _fail("lora.dropout", f"must be in [0, 1), got {self.dropout}")
        object.__setattr__(self, "modules", tuple(self.modules))
        unknown = [m for m in self.modules if m not in MODULES]
        if unknown:
            _fail("lora.modules", f"{unknown} are not among {list(MODULES)}")
        if not self.modules or len(set(self.modules)) != len(self.modules):
            _fail("lora.modules", f"must name each adapted module once, got {list(self.modules)}")
        if self.param_dtype not in DTYPES:
            _fail("lora.param_dtype", f"must be one of {sorted(DTYPES)}, got {self.param_dtype!r}")

    def layer_dims(self, model: VLAConfig) -> dict[str, tuple[int, int]]:
        """``(in, out)`` features of every adapted layer kind of ``model``."""
        llm = model.llm
        q, kv = llm.heads * llm.head_dim, llm.kv_heads * llm.head_dim
        dims = {"q_proj": (llm.hidden, q), "k_proj": (llm.hidden, kv), "v_proj": (llm.hidden, kv),
                "o_proj": (q, llm.hidden), "gate_proj": (llm.hidden, llm.mlp), "up_proj": (llm.hidden, llm.mlp),
                "down_proj": (llm.mlp, llm.hidden)}
        width = model.vision_width
        dims.update({"projector.fc1": (width, 4 * width), "projector.fc2": (4 * width, llm.hidden),
                     "projector.fc3": (llm.hidden, llm.hidden)})
        chosen = set(self.modules)
        return {k: v for k, v in dims.items() if k.split(".")[0] in chosen}


def _refuse_non_finite(value: Any, path: str) -> None:
    """Every float anywhere in a config (dataclass fields, tuples, pairs; ``path`` is the dotted field) is finite:
    ``inf`` passes the range checks written as ``x > 0`` (a learning rate, a clip norm, a mixture weight, a
    threshold) and a run would train on NaN. No float of a training run means anything as inf or NaN."""
    if isinstance(value, float):
        if not math.isfinite(value):
            _fail(path, f"must be a finite number, got {value}")
    elif dataclasses.is_dataclass(value) and not isinstance(value, type):
        for field in dataclasses.fields(value):
            _refuse_non_finite(getattr(value, field.name), f"{path}.{field.name}" if path else field.name)
    elif isinstance(value, (tuple, list)):
        for i, item in enumerate(value):
            _refuse_non_finite(item, f"{path}[{i}]")
    elif isinstance(value, dict):
        for key, item in value.items():
            _refuse_non_finite(item, f"{path}.{key}")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """A whole training run. ``batch_size`` is global; each process reads ``batch_size / process_count`` rows
    (so ``data.batch_size`` is set from it at run time). With ``micro_batch_per_device`` a step accumulates
    gradients over as many micro-batches as keep each batch shard at most that many rows, which is how the paper's
    batch of 2048 fits any device count; the result equals one big batch."""

    name: str
    model: VLAConfig
    data: PipelineConfig
    steps: int
    batch_size: int
    # At most this many rows per device (batch shard) per micro-batch; more rows are accumulated over micro-batches.
    micro_batch_per_device: int | None = None
    # Logits are computed only at up to this many target positions per row (the vocabulary has 151,936 ids);
    # a row with more targets stops the run with a clear message. None = every position (slow, memory-hungry).
    max_targets: int | None = 48
    optim: OptimConfig = OptimConfig()
    mesh: MeshConfig = MeshConfig()
    checkpoint: CheckpointConfig = CheckpointConfig()
    log: LogConfig = LogConfig()
    eval: EvalConfig = EvalConfig()
    init: InitConfig = InitConfig()
    lora: LoraConfig = LoraConfig()
    # The VLM stage: LLaVA conversations (data.llava) instead of robot episodes; data.* still sets the root
    # (data_dir), seq_len, image_size, batch, seed and tokenizer. vlm.annotations None = the robot data.
    vlm: ConversationConfig = ConversationConfig()

    def __post_init__(self):
        if not self.name or not re.fullmatch(r"[A-Za-z0-9_.+-]+", self.name):
            _fail("name", f"must be a non-empty name of letters, digits and _.+-, got {self.name!r}")
        parts = (("model", VLAConfig), ("data", PipelineConfig), ("optim", OptimConfig), ("mesh", MeshConfig),
                 ("checkpoint", CheckpointConfig), ("log", LogConfig), ("eval", EvalConfig), ("init", InitConfig),
                 ("lora", LoraConfig))
        for field, kind in parts + (("vlm", ConversationConfig),):
            if not isinstance(getattr(self, field), kind):
                _fail(field, f"must be a {kind.__name__}, got {type(getattr(self, field)).__name__}")
        _refuse_non_finite(self, "")  # every float of every sub-config (optim.lr inf, data.weights, ...)
        if self.steps < 1:
            _fail("steps", f"must be >= 1, got {self.steps}")
        if self.batch_size < 1:
            _fail("batch_size", f"must be >= 1, got {self.batch_size}")
        if self.micro_batch_per_device is not None and self.micro_batch_per_device < 1:
            _fail("micro_batch_per_device", f"must be >= 1 or None, got {self.micro_batch_per_device}")
        if self.max_targets is not None and self.max_targets < 1:
            _fail("max_targets", f"must be >= 1 or None, got {self.max_targets}")
        if self.max_targets is not None and self.max_targets >= self.data.seq_len:
            _fail("max_targets", f"{self.max_targets} must be below data.seq_len={self.data.seq_len} (or None)")
        image = self.model.dino.image_size
        if self.data.image_size != image:
            _fail("data.image_size", f"{self.data.image_size} differs from the model's image size {image} "
                                     f"(model.dino/siglip.image_size)")
        try:
            self.model.check_data(self.data)  # the optional inputs (wrist camera, proprio state) on both sides or neither
        except ValueError as err:
            _fail("data.wrist_camera/data.state", str(err))
        if self.data.tokenizer_path is None and self.model.llm.vocab < 151921:
            _fail("model.llm.vocab", f"{self.model.llm.vocab} ids cannot hold the Qwen2.5 tokenizer's 151,921 "
                                     f"(with the 256 action tokens); use 151936")
        if self.model.action_begin + self.model.num_action_tokens > self.model.llm.vocab:
            _fail("model.action_begin", "action ids do not fit the vocabulary")
        if self.init.kind == "hf" and self.model.llm.vocab != 151936 and self.init.llm_dir:
            _fail("model.llm.vocab", "an imported Qwen2.5 has 151,936 embedding rows")
        reused = self.init.statistics_sources(self.data.datasets)
        missing = sorted(set(reused) - set(self.data.datasets))
        if missing:
            _fail("init.reuse_statistics", f"{missing} are not datasets of this run (data.datasets: "
                                           f"{list(self.data.datasets)})")
        if reused and self.data.statistics_path is not None:
            _fail("init.reuse_statistics", f"conflicts with data.statistics_path={self.data.statistics_path!r}: "
                                           f"choose one source of statistics")
        if self.lora.enabled:
            if self.optim.freeze:
                _fail("optim.freeze", f"with lora.enabled only the adapters train (choose them with lora.modules); "
                                      f"got {list(self.optim.freeze)}")
            for layer, (fan_in, fan_out) in self.lora.layer_dims(self.model).items():
                if self.lora.rank > min(fan_in, fan_out):
                    _fail("lora.rank", f"{self.lora.rank} exceeds the {fan_in} x {fan_out} {layer} layer of the model")

    def replace(self, **changes) -> TrainConfig:
        return dataclasses.replace(self, **changes)

    @property
    def stage(self) -> str:
        return self.data.stage

    def to_dict(self) -> dict[str, Any]:
        return _to_jsonable(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, data: dict[str, Any], *, source: str = "config") -> TrainConfig:
        """The inverse of ``to_dict``; unknown keys and bad values name ``source`` and the field."""
        from motionvla_jax.config_io import from_dict

        try:
            return from_dict(cls, data, source=source)
        except ValueError as err:
            raise TrainConfigError(str(err)) from None

    @classmethod
    def read(cls, path: str | os.PathLike) -> TrainConfig:
        """A run file: ``configs/train/NAME.json`` or an earlier run's ``WORKDIR/config.json`` (a workdir names
        its ``config.json``); a problem is one line naming the file and the field."""
        from motionvla_jax.atomic import read_json

        path = os.path.join(path, "config.json") if os.path.isdir(path) else path
        return cls.from_dict(read_json(path, error=TrainConfigError), source=str(path))

    def resolved_mesh(self, num_devices: int) -> tuple[int, int, int]:
        return self.mesh.resolve(num_devices)

    def grad_accum(self, batch_shards: int) -> int:
        """Micro-batches per step when the batch is split ``batch_shards`` ways (mesh ``data x fsdp``): the fewest
        that keep every shard at most ``micro_batch_per_device`` rows per micro-batch (1 without it)."""
        if self.batch_size % batch_shards:
            _fail("batch_size", f"{self.batch_size} is not divisible by the {batch_shards} batch shards of the mesh "
                                f"(data x fsdp)")
        per_shard = self.batch_size // batch_shards
        if self.micro_batch_per_device is None or per_shard <= self.micro_batch_per_device:
            return 1
        accum = -(-per_shard // self.micro_batch_per_device)
        while per_shard % accum:
            accum += 1
        return accum


def data_config(config: TrainConfig, process_count: int | None = None) -> PipelineConfig:
    """The pipeline config of this process: the global batch split evenly over ``process_count`` processes (by
    default jax's)."""
    if process_count is None:
        import jax

        process_count = jax.process_count()
    return dataclasses.replace(config.data, batch_size=config.batch_size // process_count)


def validate_runtime(config: TrainConfig, *, num_devices: int, process_count: int) -> tuple[int, int, int]:
    """The checks that need the machine; returns the resolved mesh sizes. Runs before anything compiles."""
    data, fsdp, model = config.resolved_mesh(num_devices)
    if config.batch_size % process_count:
        _fail("batch_size", f"{config.batch_size} is not divisible by the {process_count} processes")
    config.grad_accum(data * fsdp)
    if not config.data.data_dir:
        _fail("data.data_dir", "is empty: pass --data-dir DIR (the tfds layout DIR/NAME/VERSION)")
    return data, fsdp, model


def _to_jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_to_jsonable(v) for v in value]
    return value
