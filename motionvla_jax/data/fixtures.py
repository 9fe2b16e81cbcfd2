"""Tiny datasets in the exact raw schema of each registered dataset, for tests and demos.

Each episode is generated from a known latent trajectory (end-effector positions, extrinsic-xyz euler angles, an
open/closed gripper) which is then written in the dataset's own raw conventions: relative or inverted grippers,
quaternions, axis-angles, 4x4 poses. Standardizing the fixture must give the latent back, which is what the tests
check. ``write_fixture`` returns the latent truth alongside the path.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from motionvla_jax import atomic
from motionvla_jax.data import registry
from motionvla_jax.data import transforms as tr
from motionvla_jax.data.schemas import RAW_SCHEMAS, RAW_SPLITS

INSTRUCTIONS = ("pick up the red block", "open the top drawer", "put the bowl on the plate",
                "push the blue cup to the left", "close the microwave")


@dataclasses.dataclass(frozen=True)
class Latent:
    """The truth one fixture episode was written from (T steps; positions/angles sampled at T + 1 points)."""

    instruction: str
    pos: np.ndarray  # float32 [T + 1, 3]
    euler: np.ndarray  # float32 [T + 1, 3], extrinsic xyz
    open: np.ndarray  # float32 [T], 1 = open

    @property
    def dpos(self) -> np.ndarray:
        return np.diff(self.pos, axis=0)

    @property
    def drot(self) -> np.ndarray:
        return np.diff(self.euler, axis=0)


@dataclasses.dataclass(frozen=True)
class Fixture:
    path: Path  # DATA_DIR/NAME/VERSION
    name: str
    file_format: str
    truth: dict[str, list[Latent]]  # per split, in record order


def make_latent(rng: np.random.Generator, num_steps: int) -> Latent:
    if num_steps < 5:
        raise ValueError(f"make_latent: need >= 5 steps for the gripper pattern, got {num_steps}")
    pos = np.cumsum(rng.normal(0, 0.01, (num_steps + 1, 3)), axis=0) + np.array([0.4, 0.0, 0.2])
    euler = np.cumsum(rng.normal(0, 0.02, (num_steps + 1, 3)), axis=0) + rng.uniform(-0.5, 0.5, 3)
    # Open first, close in the middle, maybe reopen; every block is >= 2 steps so in-between gripper values resolve.
    close_at = int(rng.integers(2, num_steps - 1))  # 2 .. T-2
    can_reopen = close_at + 2 <= num_steps - 2
    reopen_at = int(rng.integers(close_at + 2, num_steps - 1)) if can_reopen and rng.random() < 0.7 else num_steps
    open_ = np.ones(num_steps, np.float32)
    open_[close_at:reopen_at] = 0.0
    instruction = INSTRUCTIONS[int(rng.integers(len(INSTRUCTIONS)))]
    return Latent(instruction, pos.astype(np.float32), euler.astype(np.float32), open_)


def _relative_gripper(open_: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """+1 close / -1 open commands at changes (and at step 0), small sub-deadband noise elsewhere."""
    g = rng.uniform(-0.05, 0.05, open_.shape).astype(np.float32)
    changed = np.concatenate([[True], open_[1:] != open_[:-1]])
    g[changed] = np.where(open_[changed] > 0, -1.0, 1.0)
    return g


def _plus_one_closed(open_: np.ndarray) -> np.ndarray:
    return np.where(open_ > 0, -1.0, 1.0).astype(np.float32)


def _col_major_pose(pos: np.ndarray, euler: np.ndarray) -> np.ndarray:
    m = np.zeros((len(pos), 4, 4))
    m[:, :3, :3] = tr.matrix_from_euler(euler)
    m[:, :3, 3] = pos
    m[:, 3, 3] = 1
    return m.transpose(0, 2, 1).reshape(len(pos), 16)


def _put(base: np.ndarray, at: int, values: np.ndarray) -> np.ndarray:
    base = base.copy()
    base[:, at:at + values.shape[1]] = values
    return base


# Per dataset: latent -> {feature path: per-step values} in the raw conventions. Other features get filler values.
Encoder = Callable[[Latent, np.random.Generator], dict[str, np.ndarray]]


def _jaco(x: Latent, rng) -> dict:
    t = len(x.open)
    return {"action/world_vector": x.dpos, "action/gripper_closedness_action": _relative_gripper(x.open, rng)[:, None],
            "observation/end_effector_cartesian_pos": np.concatenate([x.pos[:t], tr.quaternion_from_euler(x.euler[:t])], 1)}


def _taco(x: Latent, rng) -> dict:
    t = len(x.open)
    rel = np.concatenate([x.dpos, x.drot, (2 * x.open - 1)[:, None]], 1)
    obs = _put(rng.normal(size=(t, 15)).astype(np.float32), 0, np.concatenate([x.pos[:t], x.euler[:t]], 1))
    return {"action/rel_actions_world": rel, "observation/robot_obs": obs,
            "action/actions": np.concatenate([x.pos[1:], x.euler[1:], _plus_one_closed(x.open)[:, None]], 1)}


def _viola(x: Latent, rng) -> dict:
    t = len(x.open)
    return {"action/world_vector": x.dpos, "action/rotation_delta": x.drot,
            "action/gripper_closedness_action": _plus_one_closed(x.open),
            "observation/ee_states": _col_major_pose(x.pos[:t], x.euler[:t]),
            "observation/gripper_states": (0.08 * x.open)[:, None]}


def _ur5(x: Latent, rng) -> dict:
    t = len(x.open)
    robot = rng.normal(size=(t, 15)).astype(np.float32)
    robot = _put(robot, 6, np.concatenate([x.pos[:t], tr.quaternion_from_euler(x.euler[:t])], 1))
    return {"action/world_vector": x.dpos, "action/rotation_delta": x.drot,
            "action/gripper_closedness_action": _relative_gripper(x.open, rng), "observation/robot_state": robot}


def _furniture(x: Latent, rng) -> dict:
    t = len(x.open)
    action = np.concatenate([x.dpos, tr.quaternion_from_euler(x.drot), _plus_one_closed(x.open)[:, None]], 1)
    state = _put(rng.normal(size=(t, 35)).astype(np.float32), 0,
                 np.concatenate([x.pos[:t], tr.quaternion_from_euler(x.euler[:t])], 1))
    return {"action": action, "observation/state": state}


def _hydra(x: Latent, rng) -> dict:
    t = len(x.open)
    state = np.concatenate([x.pos[:t], tr.quaternion_from_euler(x.euler[:t]), x.euler[:t],
                            rng.normal(size=(t, 17))], 1)
    return {"action": np.concatenate([x.dpos, x.drot, (1 - x.open)[:, None]], 1), "observation/state": state}


def _sailor(x: Latent, rng) -> dict:
    t = len(x.open)
    state = np.concatenate([x.pos[:t], tr.quaternion_from_euler(x.euler[:t]), (0.077 * x.open)[:, None]], 1)
    return {"action": np.concatenate([x.dpos, x.drot, _plus_one_closed(x.open)[:, None]], 1),
            "observation/state": state, "observation/state_ee": _col_major_pose(x.pos[:t], x.euler[:t]),
            "observation/state_gripper": (0.077 * x.open)[:, None]}


def _libero(x: Latent, rng) -> dict:
    t = len(x.open)
    fingers = np.stack([0.04 * x.open, -0.04 * x.open], 1)
    state = np.concatenate([x.pos[:t], tr.axis_angle_from_euler(x.euler[:t]), fingers], 1)
    return {"action": np.concatenate([x.dpos, x.drot, _plus_one_closed(x.open)[:, None]], 1),
            "observation/state": state}


def _bridge(x: Latent, rng) -> dict:
    t = len(x.open)
    gripper = x.open.copy()
    changed = np.flatnonzero(np.concatenate([[False], x.open[1:] != x.open[:-1]]))
    gripper[changed] = 0.5  # in-between at the first step of a block: binarize takes the next decided value
    noisy = np.concatenate([x.dpos, x.drot], 1) + rng.normal(0, 0.01, (t, 6))  # commanded, not reached
    action = np.concatenate([noisy, gripper[:, None]], 1)
    action[0] = 0.0  # Bridge's first step is an all-zero action
    return {"action": action, "observation/state": np.concatenate([x.pos[:t], x.euler[:t], x.open[:, None]], 1)}


def _metaworld(x: Latent, rng) -> dict:
    # No rotation action (zeros); the hand state carries the orientation as a quaternion (x, y, z, w).
    t = len(x.open)
    state = np.concatenate([x.pos[:t], tr.quaternion_from_euler(x.euler[:t]), (0.04 * x.open)[:, None]], 1)
    return {"action": np.concatenate([x.dpos, np.zeros_like(x.dpos), x.open[:, None]], 1), "observation/state": state}


ENCODERS: dict[str, Encoder] = {
    "furniture_bench_dataset_converted_externally_to_rlds": _furniture, "jaco_play": _jaco, "taco_play": _taco,
    "viola": _viola, "berkeley_autolab_ur5": _ur5, "stanford_hydra_dataset_converted_externally_to_rlds": _hydra,
    "austin_sailor_dataset_converted_externally_to_rlds": _sailor,
    **{f"libero_{s}_no_noops": _libero for s in ("spatial", "object", "goal", "10")}, "bridge_orig": _bridge,
    "metaworld_v3": _metaworld,
}


def _jpeg(image: np.ndarray) -> bytes:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="JPEG", quality=90)
    return buffer.getvalue()


encode_jpeg = _jpeg  # public name for writers outside this module (sim.generate)


def _frame(shape: tuple[int, ...], step: int, episode: int) -> np.ndarray:
    """A smooth test pattern whose colour encodes the episode and step (JPEG keeps it within a few levels)."""
    h, w, _ = shape
    image = np.empty(shape, np.uint8)
    image[..., 0] = (np.arange(w)[None, :] * 255 // max(w - 1, 1)).astype(np.uint8)
    image[..., 1] = (40 * step) % 256
    image[..., 2] = (60 * episode + 30) % 256
    return image


def _filler(spec: tuple, rng: np.random.Generator, step: int, episode: int, latent: Latent):
    kind = spec[0]
    if kind == "image":
        return _jpeg(_frame(spec[1], step, episode))
    if kind == "text":
        return latent.instruction
    if kind == "scalar":
        return np.zeros((), spec[1]) if spec[1] != "float32" else np.float32(rng.normal())
    return (rng.normal(size=spec[1]) if spec[2] == "float32" else np.zeros(spec[1])).astype(spec[2])


_STEP_VALUES = {"is_first": lambda t, n: t == 0, "is_last": lambda t, n: t == n - 1,
                "is_terminal": lambda t, n: t == n - 1, "reward": lambda t, n: np.float32(t == n - 1),
                "discount": lambda t, n: np.float32(1.0)}


def _build_step(schema: dict, prefix: str, t: int, values: dict, rng, episode: int, n: int, latent: Latent) -> dict:
    step = {}
    for key, spec in schema.items():
        path = f"{prefix}{key}"
        if isinstance(spec, dict):
            step[key] = _build_step(spec, path + "/", t, values, rng, episode, n, latent)
        elif path in values:
            value = values[path][t]
            step[key] = np.asarray(value, dtype=spec[2] if spec[0] == "tensor" else spec[1]) \
                if spec[0] in ("tensor", "scalar") else value
        elif path in _STEP_VALUES:
            step[key] = _STEP_VALUES[path](t, n)
        else:
            step[key] = _filler(spec, rng, t, episode, latent)
    return step


def make_episode(name: str, episode: int, latent: Latent, rng: np.random.Generator) -> dict:
    """One raw episode of dataset ``name`` (nested dict in its tfds schema) written from ``latent``."""
    schema = RAW_SCHEMAS[name]
    values = ENCODERS[name](latent, rng)
    n = len(latent.open)
    steps = [_build_step(schema["steps"], "", t, values, rng, episode, n, latent) for t in range(n)]
    out = {"steps": steps}
    if "episode_metadata" in schema:
        meta = {}
        for key, spec in schema["episode_metadata"].items():
            if key == "file_path":
                meta[key] = f"/fixtures/{name}/episode_{episode}.npy"
            elif key == "episode_id":
                meta[key] = np.int32(episode)
            elif spec == ("text",):
                meta[key] = "fixture"
            else:
                meta[key] = np.bool_(True)
        out["episode_metadata"] = meta
    return out


def write_fixture(name: str, data_dir: str | Path, *, num_episodes: int = 3, seed: int = 0,
                  file_format: str = "array_record", num_steps: int | tuple[int, int] = (8, 12),
                  num_shards: int = 2) -> Fixture:
    """Write a tiny copy of registered dataset ``name`` at ``data_dir/NAME/VERSION`` in its real raw schema.

    ``file_format`` is ``"array_record"`` (one shard per split, via tfds) or ``"tfrecord"`` (``num_shards`` files
    per split in TFRecord framing, like the OXE releases). Additional splits of the real release get one episode.
    """
    if file_format not in ("array_record", "tfrecord"):
        raise ValueError(f"write_fixture({name!r}): file_format must be 'array_record' or 'tfrecord'")
    if num_episodes < 1:
        raise ValueError(f"write_fixture({name!r}): num_episodes must be >= 1, got {num_episodes}")
    spec = registry.get(name)
    lo, hi = (num_steps, num_steps) if isinstance(num_steps, int) else num_steps
    if lo < 5 or hi < lo:
        raise ValueError(f"write_fixture({name!r}): num_steps needs 5 <= low <= high for the gripper pattern, "
                         f"got {num_steps}")
    rng = np.random.default_rng(seed)
    splits = RAW_SPLITS[name]
    truth: dict[str, list[Latent]] = {}
    episodes: dict[str, list[dict]] = {}
    for i, split in enumerate(splits):
        count = num_episodes if i == 0 else 1
        truth[split] = [make_latent(rng, int(rng.integers(lo, hi + 1))) for _ in range(count)]
        episodes[split] = [make_episode(name, e, latent, rng) for e, latent in enumerate(truth[split])]
    final = Path(data_dir) / name / spec.versions[0]
    if (final / "dataset_info.json").exists():
        raise ValueError(f"write_fixture({name!r}): {final} already exists")
    if final.exists():  # no dataset_info.json: what an interrupted older writer left; rebuilt from scratch
        shutil.rmtree(final) if final.is_dir() else final.unlink()
    with tempfile.TemporaryDirectory(prefix="motionvla_fixture_") as scratch:
        written = _prepare_array_record(name, spec.versions[0], episodes, Path(scratch))
        # Built beside the target and renamed into place: a kill leaves no directory that looks finished.
        with atomic.atomic_dir(final) as work:
            if file_format == "array_record":
                shutil.copytree(written, work, dirs_exist_ok=True)
                _match_release_metadata(work)
            else:
                _to_tfrecord(written, work, name, splits, num_shards)
                _match_release_metadata(work)
    return Fixture(final, name, file_format, truth)


def _match_release_metadata(dataset_dir: Path) -> None:
    """Drop ``disableShuffling`` from ``dataset_info.json``: real releases do not set it, and loaders such as
    OpenVLA's dlimp refuse datasets that do (they need ``interleave_cycle_length != 1``). The fixture is built with
    shuffling disabled only so its record order equals generation order; readers never depend on that flag."""
    path = dataset_dir / "dataset_info.json"
    info = json.loads(path.read_text())
    if info.pop("disableShuffling", None) is not None:
        atomic.write_text(path, json.dumps(info, indent=2))


def write_episodes(name: str, version: str, episodes: dict[str, list[dict]], data_dir: str | Path, *,
                   schema: dict | None = None, description: str | None = None) -> Path:
    """Write raw episodes (nested dicts, images as encoded bytes) as a tfds array_record dataset at
    ``data_dir/NAME/VERSION`` with the same writer as the fixtures; ``schema`` defaults to ``RAW_SCHEMAS[name]``.
    Used by ``sim.generate`` for real simulator data."""
    final = Path(data_dir) / name / version
    if final.exists():
        raise ValueError(f"write_episodes({name!r}): {final} already exists")
    with tempfile.TemporaryDirectory(prefix="motionvla_rlds_") as scratch:
        written = _prepare_array_record(name, version, episodes, Path(scratch), schema=schema,
                                        description=description)
        with atomic.atomic_dir(final) as work:  # renamed into place when complete
            shutil.copytree(written, work, dirs_exist_ok=True)
            _match_release_metadata(work)
    return final


def _prepare_array_record(name: str, version: str, episodes: dict[str, list[dict]], scratch: Path, *,
                          schema: dict | None = None, description: str | None = None) -> Path:
    import tensorflow_datasets as tfds

    from motionvla_jax.data.schemas import to_tfds_features

    features = to_tfds_features(RAW_SCHEMAS[name] if schema is None else schema)

    with tfds.core.registered.skip_registration():
        class FixtureBuilder(tfds.core.GeneratorBasedBuilder):
            VERSION = tfds.core.Version(version)
            # No source file to look for checksums beside: this class is built at run time.
            code_path = None

            def _info(self):
                # disable_shuffling keeps record order = generation order, so tests can match the truth.
                return tfds.core.DatasetInfo(builder=self, features=features, disable_shuffling=True,
                                             description=description)

            def _split_generators(self, dl_manager):
                return {split: self._generate_examples(split) for split in episodes}

            def _generate_examples(self, split):
                for i, episode in enumerate(episodes[split]):
                    yield i, episode

        FixtureBuilder.name = name
    builder = FixtureBuilder(data_dir=str(scratch / "data"), file_format="array_record")
    with _quiet_tfds():
        builder.download_and_prepare(download_dir=str(scratch / "downloads"))
    return Path(builder.data_dir)


@contextlib.contextmanager
def _quiet_tfds():
    """No "Downloading and preparing dataset ..." banner and no tqdm bars from tfds while a fixture is written
    (nothing is downloaded; the banner and bars only confuse). tfds' progress switch is restored afterwards."""
    from tensorflow_datasets.core.utils import tqdm_utils

    active = getattr(tqdm_utils, "_active", True)
    tqdm_utils.display_progress_bar(False)
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            yield
    finally:
        tqdm_utils.display_progress_bar(active)


def _to_tfrecord(src: Path, dst: Path, name: str, splits: tuple[str, ...], num_shards: int) -> None:
    import tensorflow_datasets as tfds
    from array_record.python.array_record_module import ArrayRecordReader

    from motionvla_jax.data.convert_format import rewrite_dataset_info, write_tfrecord_shards

    builder = tfds.builder_from_directory(str(src))
    dst.mkdir(parents=True, exist_ok=True)
    lengths = {}
    for split in splits:
        records = []
        for path in builder.info.splits[split].filepaths:
            reader = ArrayRecordReader(str(path))
            records.extend(reader.read(list(range(reader.num_records()))))
            reader.close()
        lengths[split] = write_tfrecord_shards(records, dst, name, split, min(num_shards, len(records)))
    rewrite_dataset_info(src, dst, "tfrecord", lengths)
