"""`PipelineConfig`: everything that decides which batches the input pipeline produces, validated on construction."""

from __future__ import annotations

import dataclasses

from motionvla_jax import motion
from motionvla_jax.data.augment import AugmentConfig
from motionvla_jax.tokens import STAGES, PromptConfig

MOTION_METHODS = ("adaptive", "fixed")
MOTION_SIGNALS = ("auto", "states", "actions")


@dataclasses.dataclass(frozen=True)
class MotionLabeler:
    """How one dataset of a mixture gets its motion labels (the paper tuned its fixed baseline per dataset).

    method / config: the labeler and its config (None = its defaults). signal: what it reads: "states" the
    realized end-effector path (the dataset must record it), "actions" the standardized actions, "auto" the
    registry's choice for the dataset (its path where recorded, except where its actions are the path's own
    deltas, as Bridge's). fixed_relative_threshold: fixed method only: θ = this x the dataset's typical translation
    step, max over x, y, z of (q99 - q01) / 2 of the labeler's input (so one number serves datasets in metres,
    centimetres or [-1, 1] commands); it replaces config.threshold. Plain JSON objects and lists are accepted.
    """

    method: str = "adaptive"
    config: motion.AdaptiveConfig | motion.FixedConfig | None = None
    signal: str = "auto"
    fixed_relative_threshold: float | None = None

    def __post_init__(self):
        if self.method not in MOTION_METHODS:
            raise ValueError(f"MotionLabeler.method must be one of {MOTION_METHODS}, got {self.method!r}")
        expected = motion.AdaptiveConfig if self.method == "adaptive" else motion.FixedConfig
        if isinstance(self.config, dict):
            known = {f.name for f in dataclasses.fields(expected)}
            unknown = sorted(set(self.config) - known)
            if unknown:
                raise ValueError(f"MotionLabeler.config: unknown {expected.__name__} field(s) {unknown}")
            object.__setattr__(self, "config", expected(**{k: tuple(v) if isinstance(v, list) else v
                                                           for k, v in self.config.items()}))
        if self.config is not None and not isinstance(self.config, expected):
            raise ValueError(f"MotionLabeler.config must be a {expected.__name__} for method {self.method!r}, got "
                             f"{type(self.config).__name__}")
        if self.signal not in MOTION_SIGNALS:
            raise ValueError(f"MotionLabeler.signal must be one of {MOTION_SIGNALS}, got {self.signal!r}")
        rel = self.fixed_relative_threshold
        if rel is not None and (self.method != "fixed" or not (isinstance(rel, (int, float)) and rel > 0)):
            raise ValueError(f"MotionLabeler.fixed_relative_threshold must be None, or a number > 0 with method "
                             f"'fixed'; got {rel!r} with method {self.method!r}")

    def fixed_config(self, q01, q99) -> motion.FixedConfig | None:
        """The fixed method's config with θ resolved from the dataset's statistics of the labeler's input."""
        import numpy as np

        config = self.config
        if self.method != "fixed" or self.fixed_relative_threshold is None:
            return config
        half_range = (np.asarray(q99, np.float64)[:3] - np.asarray(q01, np.float64)[:3]) / 2
        unit = float(half_range.max()) if half_range.max() > 0 else 1.0
        return dataclasses.replace(config or motion.FixedConfig(), threshold=self.fixed_relative_threshold * unit)


def _as_labelers(value, datasets: tuple[str, ...]) -> tuple[tuple[str, MotionLabeler], ...]:
    """`motion_labelers` from a mapping or pairs of (dataset, MotionLabeler or its JSON object), checked."""
    items = value.items() if isinstance(value, dict) else value
    out = []
    for item in items:
        if not (isinstance(item, (tuple, list)) and len(item) == 2 and isinstance(item[0], str)):
            raise ValueError(f"PipelineConfig.motion_labelers: expected (dataset, labeler) pairs, got {item!r}")
        name, labeler = item
        if isinstance(labeler, dict):
            labeler = MotionLabeler(**labeler)
        if not isinstance(labeler, MotionLabeler):
            raise ValueError(f"PipelineConfig.motion_labelers[{name!r}]: expected a MotionLabeler or its JSON object, "
                             f"got {type(labeler).__name__}")
        if name not in datasets:
            raise ValueError(f"PipelineConfig.motion_labelers names {name!r}, which is not in datasets {datasets}")
        out.append((name, labeler))
    names = [n for n, _ in out]
    if len(set(names)) != len(names):
        raise ValueError(f"PipelineConfig.motion_labelers names a dataset twice: {names}")
    return tuple(out)


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """Everything that decides which batches the pipeline produces (plus how fast: workers, threads)."""

    datasets: tuple[str, ...]
    data_dir: str
    stage: str = "pretrain"  # "pretrain" | "finetune" | "action_only" (tokens.STAGES)
    batch_size: int = 8  # per process
    seq_len: int = 128
    weights: tuple[float, ...] | None = None  # one per dataset; default 1.0 each
    balance_by_size: bool = True  # weights x number of steps (OpenVLA balance_weights)
    split: str = "train"
    image_size: int = 224
    augment: bool = True  # training augmentation; False = plain resize (evaluation)
    augment_config: AugmentConfig = AugmentConfig()
    seed: int = 0
    shuffle: bool = True
    # Steps are shuffled within blocks of this many episodes (episodes themselves globally): one episode read serves
    # all its steps (order.py). None = step-level global shuffle, which reads a whole episode for most samples.
    shuffle_block_episodes: int | None = 32
    # A frame budget for the step shuffle instead of a fixed block: each dataset's block holds about
    # shuffle_frames x (its sampling probability) / (its mean episode length) episodes, and the episode cache one
    # block per dataset and 10% more, so a reader keeps about shuffle_frames frames (images stay encoded) and reads
    # every episode once per epoch. OpenVLA's shuffle buffer is 256k frames. None = shuffle_block_episodes.
    shuffle_frames: int | None = None
    num_epochs: int | None = None  # None repeats forever (training)
    strict: bool = False  # raise on bad data instead of skipping and counting it
    num_workers: int = 0  # grain worker processes (0 = load in this process)
    read_threads: int = 1  # threads per process computing records (PIL releases the GIL while resampling)
    prefetch: int = 4  # records buffered by the reader, batches buffered per worker
    motion_method: str = "adaptive"
    motion_config: motion.AdaptiveConfig | motion.FixedConfig | None = None
    # Per-dataset labelers, (dataset, MotionLabeler) pairs (or a {dataset: {...}} mapping); a dataset not named
    # here is labelled with motion_method / motion_config from the registry's signal.
    motion_labelers: tuple[tuple[str, MotionLabeler], ...] = ()
    statistics_path: str | None = None  # dataset_statistics.json; None = computed once and cached by data.stats
    tokenizer_path: str | None = None  # Qwen2.5 tokenizer dir; None = the shipped BPE files
    prompt_config: PromptConfig = PromptConfig()
    episode_cache: int | None = None  # episodes (+ motion codes) kept per process; None = 2 blocks per dataset
    log_every_s: float = 60.0
    # Optional model inputs (the model's VLAConfig.wrist_camera / state_dim must agree): the wrist camera of each
    # dataset (DatasetSpec.wrist_image_key; Batch.wrist_images, augmented like the primary with its own draw) and
    # its raw proprio vector (DatasetSpec.proprio_key; Batch.state, normalized with the dataset's "state" q01/q99).
    wrist_camera: bool = False
    state: bool = False
    # "finetune" stage only: this share of training samples is built without the motion turn (as "action_only":
    # action targets only), drawn per sample from the record's rng, so a policy can also act without speaking motion.
    motion_drop_rate: float = 0.0

    def __post_init__(self):
        if isinstance(self.datasets, str) or not self.datasets:
            raise ValueError(f"PipelineConfig.datasets must be a non-empty tuple of names, got {self.datasets!r}")
        object.__setattr__(self, "datasets", tuple(self.datasets))
        if len(set(self.datasets)) != len(self.datasets):
            raise ValueError(f"PipelineConfig.datasets names a dataset twice: {self.datasets}")
        if self.weights is not None:
            object.__setattr__(self, "weights", tuple(float(w) for w in self.weights))
            if len(self.weights) != len(self.datasets) or any(not w >= 0 for w in self.weights):
                raise ValueError(f"PipelineConfig.weights must be {len(self.datasets)} non-negative numbers "
                                 f"(one per dataset), got {self.weights}")
        if self.stage not in STAGES:
            raise ValueError(f"PipelineConfig.stage must be one of {STAGES}, got {self.stage!r}")
        for name in ("batch_size", "seq_len", "image_size", "prefetch", "read_threads"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"PipelineConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("shuffle_block_episodes", "episode_cache", "shuffle_frames"):
            if getattr(self, name) is not None and int(getattr(self, name)) < 1:
                raise ValueError(f"PipelineConfig.{name} must be None or >= 1, got {getattr(self, name)}")
        if self.num_workers < 0:
            raise ValueError(f"PipelineConfig.num_workers must be >= 0, got {self.num_workers}")
        if self.num_epochs is not None and self.num_epochs < 1:
            raise ValueError(f"PipelineConfig.num_epochs must be None (forever) or >= 1, got {self.num_epochs}")
        if not 0 <= self.seed < 2**31:
            raise ValueError(f"PipelineConfig.seed must be in [0, 2**31), got {self.seed}")
        if self.motion_method not in MOTION_METHODS:
            raise ValueError(f"PipelineConfig.motion_method must be one of {MOTION_METHODS}, got "
                             f"{self.motion_method!r}")
        expected = motion.AdaptiveConfig if self.motion_method == "adaptive" else motion.FixedConfig
        if self.motion_config is not None and not isinstance(self.motion_config, expected):
            raise ValueError(f"PipelineConfig.motion_config must be a {expected.__name__} for method "
                             f"{self.motion_method!r}, got {type(self.motion_config).__name__}")
        object.__setattr__(self, "motion_labelers", _as_labelers(self.motion_labelers, self.datasets))
        for name in ("wrist_camera", "state"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"PipelineConfig.{name} must be true or false, got {getattr(self, name)!r}")
        if not 0.0 <= self.motion_drop_rate < 1.0 or (self.motion_drop_rate and self.stage != "finetune"):
            raise ValueError(f"PipelineConfig.motion_drop_rate must be in [0, 1) and only used with stage 'finetune', "
                             f"got {self.motion_drop_rate} with stage {self.stage!r}")
        if not self.log_every_s > 0:
            raise ValueError(f"PipelineConfig.log_every_s must be > 0, got {self.log_every_s}")

    def labeler_for(self, dataset: str) -> MotionLabeler:
        """The motion labeler of one dataset of the mixture."""
        for name, labeler in self.motion_labelers:
            if name == dataset:
                return labeler
        return MotionLabeler(method=self.motion_method, config=self.motion_config)

    @property
    def cache_episodes(self) -> int:
        """Capacity of the per-process episode cache: two shuffle blocks of every dataset unless set."""
        if self.episode_cache is not None:
            return self.episode_cache
        return 2 * (self.shuffle_block_episodes or 16) * len(self.datasets)
