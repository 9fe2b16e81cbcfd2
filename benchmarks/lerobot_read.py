"""Read throughput of a LeRobot v3 source (parquet + frame-exact mp4 decoding), on a synthetic dataset in the real
layout: episodes of 224x224 video at 10 fps, libx264 (crf 23, GOP 20, as recorded data typically is).

    .venv/bin/python benchmarks/lerobot_read.py --episodes 4 --frames 200
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--size", type=int, default=224)
    args = parser.parse_args()
    import av
    import pyarrow as pa
    import pyarrow.parquet as pq

    from motionvla_jax.data import declared, sources
    from tests.test_lerobot import DECLARATION, KEY, NAME

    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / NAME
        for sub in ("meta/episodes/chunk-000", "data/chunk-000", f"videos/{KEY}/chunk-000"):
            (base / sub).mkdir(parents=True)
        n, e, fps = args.frames, args.episodes, DECLARATION["fps"]
        total = n * e
        rng = np.random.default_rng(0)
        frame_index = np.tile(np.arange(n), e)
        vec = lambda: pa.array(list(rng.normal(0, 0.02, (total, 7)).astype(np.float32)), pa.list_(pa.float32(), 7))
        pq.write_table(pa.table({"action": vec(), "observation.state": vec(),
                                 "timestamp": pa.array((frame_index / fps).astype(np.float32)),
                                 "frame_index": pa.array(frame_index), "episode_index": pa.array(np.repeat(np.arange(e), n)),
                                 "index": pa.array(np.arange(total)), "task_index": pa.array(np.zeros(total, np.int64))}),
                       base / "data/chunk-000/file-000.parquet")
        t0 = time.perf_counter()
        with av.open(str(base / f"videos/{KEY}/chunk-000/file-000.mp4"), "w") as container:
            stream = container.add_stream("libx264", rate=fps, options={"crf": "23", "g": "20"})
            stream.width = stream.height = args.size
            stream.pix_fmt = "yuv420p"
            y, x = np.mgrid[:args.size, :args.size]
            for i in range(total):
                image = np.stack([(x + 3 * i) % 256, (y + i) % 256, np.full_like(x, i % 256)], -1).astype(np.uint8)
                container.mux(stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")))
            container.mux(stream.encode())
        encode_s = time.perf_counter() - t0
        starts = np.arange(e) * n
        pq.write_table(pa.table({"episode_index": pa.array(np.arange(e)), "length": pa.array(np.full(e, n)),
                                 "data/chunk_index": pa.array(np.zeros(e, np.int64)),
                                 "data/file_index": pa.array(np.zeros(e, np.int64)),
                                 f"videos/{KEY}/chunk_index": pa.array(np.zeros(e, np.int64)),
                                 f"videos/{KEY}/file_index": pa.array(np.zeros(e, np.int64)),
                                 f"videos/{KEY}/from_timestamp": pa.array(starts / fps)}),
                       base / "meta/episodes/chunk-000/file-000.parquet")
        pq.write_table(pa.table({"task_index": pa.array([0]), "task": pa.array(["pick up the cube"])}),
                       base / "meta/tasks.parquet")
        feature = {"dtype": "float32", "shape": [7]}
        info = {"codebase_version": "v3.0", "fps": fps, "splits": {"train": f"0:{e}"},
                "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
                "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
                "features": {KEY: {"dtype": "video", "shape": [args.size, args.size, 3]}, "action": feature,
                             "observation.state": feature}}
        (base / "meta/info.json").write_text(json.dumps(info))
        (base / declared.DECLARATION_FILE).write_text(json.dumps(DECLARATION))
        source = sources.open_dataset(NAME, tmp)
        t0 = time.perf_counter()
        for i in range(len(source)):
            episode = source[i]
            assert len(episode) == n
        read_s = time.perf_counter() - t0
    print(f"{e} episodes x {n} frames of {args.size}x{args.size}: encode {total / encode_s:.0f} frames/s; "
          f"read (parquet + seek + decode + standardize) {total / read_s:.0f} frames/s, "
          f"{read_s / e * 1e3:.0f} ms/episode")


if __name__ == "__main__":
    main()
