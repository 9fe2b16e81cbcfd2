"""LeRobot v3 datasets (written here in the real layout: parquet via pyarrow, mp4 via PyAV): frame-exact images
against the parquet timestamps, the declaration, statistics, pickling, and one grain pipeline mixing it with RLDS."""

import io
import json
import pickle

import numpy as np
import pytest

av = pytest.importorskip("av")
pa = pytest.importorskip("pyarrow")
import pyarrow.parquet as pq  # noqa: E402

from motionvla_jax.data import declared, pipeline, sources, stats  # noqa: E402
from motionvla_jax.data.errors import MissingFieldError  # noqa: E402
from motionvla_jax.data.lerobot import LeRobotSource  # noqa: E402

NAME = "my_so100"
KEY = "observation.images.front"
FPS = 10
LENGTHS = (7, 9)
DECLARATION = {
    "name": NAME, "format": "lerobot", "fps": FPS, "image_key": KEY,
    "action": {"key": "action", "encoding": "delta", "rotation": "euler", "gripper_at": 6,
               "gripper": {"range": [0, 100], "open": "high"}},
    "state": {"key": "observation.state", "rotation": "euler"},
}


def _level(frame: int) -> int:
    return 20 + 9 * frame  # a gray level per global video frame: decoding must give back exactly the wanted frame


def write_lerobot(root, rng):
    """A v3 dataset: two episodes in one data file and one video file (episode 1 starts mid-file)."""
    base = root / NAME
    (base / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    (base / "data" / "chunk-000").mkdir(parents=True)
    video_dir = base / "videos" / KEY / "chunk-000"
    video_dir.mkdir(parents=True)
    total = sum(LENGTHS)
    actions = rng.normal(0, 0.02, (total, 7)).astype(np.float32)
    actions[:, 6] = rng.choice([0.0, 100.0], total)
    state = rng.normal(0, 0.2, (total, 7)).astype(np.float32)
    episode_index = np.repeat(np.arange(len(LENGTHS)), LENGTHS)
    frame_index = np.concatenate([np.arange(n) for n in LENGTHS])
    data = pa.table({
        "action": pa.array(list(actions), pa.list_(pa.float32(), 7)),
        "observation.state": pa.array(list(state), pa.list_(pa.float32(), 7)),
        "timestamp": pa.array((frame_index / FPS).astype(np.float32)),
        "frame_index": pa.array(frame_index.astype(np.int64)), "episode_index": pa.array(episode_index),
        "index": pa.array(np.arange(total)), "task_index": pa.array(episode_index),
    })
    pq.write_table(data, base / "data" / "chunk-000" / "file-000.parquet")
    with av.open(str(video_dir / "file-000.mp4"), "w") as container:
        stream = container.add_stream("libx264", rate=FPS, options={"crf": "0", "g": "4"})
        stream.width = stream.height = 32
        stream.pix_fmt = "yuv420p"
        for i in range(total):
            frame = av.VideoFrame.from_ndarray(np.full((32, 32, 3), _level(i), np.uint8), format="rgb24")
            container.mux(stream.encode(frame))
        container.mux(stream.encode())
    starts = np.cumsum((0,) + LENGTHS[:-1])
    pq.write_table(pa.table({
        "episode_index": pa.array(np.arange(len(LENGTHS))), "tasks": pa.array([["pick"], ["place"]]),
        "length": pa.array(np.array(LENGTHS)), "data/chunk_index": pa.array([0, 0]), "data/file_index": pa.array([0, 0]),
        "dataset_from_index": pa.array(starts), "dataset_to_index": pa.array(starts + np.array(LENGTHS)),
        f"videos/{KEY}/chunk_index": pa.array([0, 0]), f"videos/{KEY}/file_index": pa.array([0, 0]),
        f"videos/{KEY}/from_timestamp": pa.array(starts / FPS),
        f"videos/{KEY}/to_timestamp": pa.array((starts + np.array(LENGTHS)) / FPS),
    }), base / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    pq.write_table(pa.table({"task_index": pa.array([0, 1]), "task": pa.array(["pick up the cube", "place it"])}),
                   base / "meta" / "tasks.parquet")
    vec = {"dtype": "float32", "shape": [7], "names": None}
    info = {"codebase_version": "v3.0", "robot_type": "so100", "total_episodes": len(LENGTHS), "total_frames": total,
            "total_tasks": 2, "chunks_size": 1000, "fps": FPS, "splits": {"train": "0:2"},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
            "features": {KEY: {"dtype": "video", "shape": [32, 32, 3], "names": ["height", "width", "channels"]},
                         "action": vec, "observation.state": vec,
                         **{k: {"dtype": d, "shape": [1], "names": None} for k, d in
                            (("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"),
                             ("index", "int64"), ("task_index", "int64"))}}}
    (base / "meta" / "info.json").write_text(json.dumps(info))
    (base / declared.DECLARATION_FILE).write_text(json.dumps(DECLARATION))
    return actions, state


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("lerobot")
    actions, state = write_lerobot(root, np.random.default_rng(0))
    return root, actions, state


def test_frames_are_exact_against_parquet_timestamps_and_actions_standardized(data_dir):
    root, actions, state = data_dir
    source = sources.open_dataset(NAME, root)
    assert isinstance(source, LeRobotSource) and len(source) == 2
    start = 0
    for e, n in enumerate(LENGTHS):
        episode = source[e]
        assert episode.episode == e and len(episode) == n and episode.fps == FPS
        assert episode.instruction == ("pick up the cube", "place it")[e]
        levels = episode.images.reshape(n, -1).mean(1)
        np.testing.assert_allclose(levels, [_level(start + t) for t in range(n)], atol=1.5)  # neighbours are 9 apart
        np.testing.assert_allclose(episode.actions[:, :6], actions[start:start + n, :6], atol=1e-7)
        np.testing.assert_array_equal(episode.actions[:, 6], actions[start:start + n, 6] / 100)
        np.testing.assert_allclose(episode.states[:, :6], state[start:start + n, :6], atol=1e-7)
        start += n


def test_source_pickles_and_a_timestamp_off_the_frame_grid_names_file_and_step(data_dir, tmp_path):
    root, _, _ = data_dir
    source = sources.open_dataset(NAME, root, "train")
    clone = pickle.loads(pickle.dumps(source))
    np.testing.assert_array_equal(clone[1].images, source[1].images)
    table = pq.read_table(root / NAME / "data" / "chunk-000" / "file-000.parquet")
    ts = table.column("timestamp").to_numpy().copy()
    ts[LENGTHS[0] + 3] += 0.04  # episode 1, step 3: between two frames
    broken = tmp_path / "broken"
    import shutil

    shutil.copytree(root / NAME, broken / NAME)
    pq.write_table(table.set_column(table.column_names.index("timestamp"), "timestamp", pa.array(ts)),
                   broken / NAME / "data" / "chunk-000" / "file-000.parquet")
    with pytest.raises(MissingFieldError, match=r"file .*file-000\.mp4, episode 1, step 3, field "
                                                r"'observation.images.front': no video frame within"):
        sources.open_dataset(NAME, broken)[1]


def test_declaration_is_checked_against_info_json(data_dir, tmp_path):
    root, _, _ = data_dir
    import shutil

    shutil.copytree(root / NAME, tmp_path / NAME)
    bad = {**DECLARATION, "image_key": "observation.images.wrist",
           "state": {"key": "observation.state", "rotation": "quaternion", "rotation_at": 4}}
    (tmp_path / NAME / declared.DECLARATION_FILE).write_text(json.dumps(bad))
    with pytest.raises(declared.DeclarationError) as info:
        sources.open_dataset(NAME, tmp_path)
    info_json = str(tmp_path / NAME / "meta" / "info.json")
    assert len(info.value.problems) == 2
    assert all(line.startswith(f"{info_json}: ") for line in info.value.problems)
    assert "observation.images.wrist: declared as the image" in str(info.value)
    assert "observation.state: the state layout needs a vector of at least 8 values" in str(info.value)


def test_statistics_of_a_lerobot_dataset(data_dir):
    root, actions, _ = data_dir
    entry = stats.dataset_statistics(NAME, root, use_cache=False, stream=io.StringIO())
    expected = np.concatenate([actions[:, :6], actions[:, 6:] / 100], 1).astype(np.float64)
    assert entry["num_trajectories"] == 2 and entry["num_transitions"] == sum(LENGTHS)
    np.testing.assert_allclose(entry["action"]["q01"], np.quantile(expected, 0.01, 0), atol=1e-6)
    np.testing.assert_allclose(entry["action"]["mean"], expected.mean(0), atol=1e-6)


def test_grain_pipeline_mixes_lerobot_with_a_declared_rlds_dataset(data_dir):
    from tests.test_own_datasets import DECLARATION as RLDS_DECLARATION, NAME as RLDS_NAME, SCHEMA, _episode
    from motionvla_jax.data import fixtures

    root, _, _ = data_dir
    rng = np.random.default_rng(5)
    if not (root / RLDS_NAME).exists():
        fixtures.write_episodes(RLDS_NAME, "1.0.0", {"train": [_episode(rng, 8, e)[0] for e in range(2)]}, root,
                                schema=SCHEMA)
        (root / RLDS_NAME / declared.DECLARATION_FILE).write_text(json.dumps(RLDS_DECLARATION))
    config = pipeline.PipelineConfig(datasets=(NAME, RLDS_NAME), data_dir=str(root), stage="finetune",
                                     batch_size=8, seq_len=96, augment=False, log_every_s=3600.0, strict=True)
    pipe = pipeline.build_pipeline(config, process_index=0, process_count=1)
    assert [plan.fps for plan in pipe.plans] == [FPS, 10.0]
    batch = next(iter(pipe))
    assert batch.images.shape[0] == 8 and set(np.unique(batch.dataset_index)) <= {0, 1}
    assert np.all(np.abs(batch.actions[:, :6]) <= 1) and batch.motion_codes.shape == (8, 6)
    assert int(batch.loss_mask.sum()) > 0


def test_image_features_stored_in_the_parquet_as_png_bytes(data_dir, tmp_path):
    import shutil

    from PIL import Image

    root, _, _ = data_dir
    shutil.copytree(root / NAME, tmp_path / NAME, ignore=shutil.ignore_patterns("videos", "dataset_statistics_*"))
    data_file = tmp_path / NAME / "data" / "chunk-000" / "file-000.parquet"
    table = pq.read_table(data_file)
    pngs = []
    for i in range(table.num_rows):
        buffer = io.BytesIO()
        Image.fromarray(np.full((8, 8, 3), _level(i), np.uint8)).save(buffer, format="PNG")
        pngs.append({"bytes": buffer.getvalue(), "path": None})
    pq.write_table(table.append_column(KEY, pa.array(pngs, pa.struct([("bytes", pa.binary()), ("path", pa.string())]))),
                   data_file)
    info = json.loads((tmp_path / NAME / "meta" / "info.json").read_text())
    info["features"][KEY] = {"dtype": "image", "shape": [8, 8, 3], "names": ["height", "width", "channel"]}
    (tmp_path / NAME / "meta" / "info.json").write_text(json.dumps(info))
    episode = sources.open_dataset(NAME, tmp_path)[1].decode_images()
    assert episode.images.shape == (LENGTHS[1], 8, 8, 3)
    np.testing.assert_array_equal(episode.images[:, 0, 0, 0], [_level(LENGTHS[0] + t) for t in range(LENGTHS[1])])
