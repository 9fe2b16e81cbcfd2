"""Load test of `motionvla serve` on loopback: N concurrent openpi clients, 1,000 malformed requests, memory over time.

    .venv/bin/python benchmarks/server_load.py [--clients 8 --requests 40 --malformed 1000 --max-batch 1]

The server runs in a child process (a tiny random-weight policy on the real vocabulary, the real ``PolicyServer``) so
its memory is measured alone (RSS via psutil). The parent runs ``--clients`` threads of the published
``openpi-client`` sending valid requests (some with a motion override) while ``--bad-clients`` raw websocket clients
send ``--malformed`` bad frames of ten kinds (missing keys, wrong dtype or shape, bad motion text, empty prompt, not
msgpack, a text frame, a non-map, a short ndarray buffer, a frame over the size limit). Checks: every valid request
gets actions [1, 7], every bad one gets an error text frame and its connection keeps working, the server still
answers ``/healthz``, and the RSS after the run is within a few MB of the RSS after warm-up.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import os
import statistics
import subprocess
import sys
import threading
import time
import urllib.request
import warnings

import numpy as np

DATASET = "libero_spatial_no_noops"
STATS = {DATASET: {"action": {"q01": [-0.9] * 6 + [0.0], "q99": [0.9] * 6 + [1.0], "min": [-1.0] * 6 + [0.0],
                              "max": [1.0] * 6 + [1.0], "mask": [True] * 6 + [False]}}}
LIMIT_MB = 1.0


def child(max_batch: int) -> None:
    """The server process: prints the port, then serves until killed."""
    from flax import nnx

    from motionvla_jax.data.pipeline_config import PipelineConfig
    from motionvla_jax.models.vla import VLA, VLAConfig
    from motionvla_jax.policy import Policy
    from motionvla_jax.policy.server import PolicyServer, ServerConfig

    base = VLAConfig.preset("tiny")
    cfg = base.replace(llm=base.llm.replace(vocab=151936), action_begin=151665)
    model = nnx.jit(lambda: VLA(cfg, rngs=nnx.Rngs(0)))()
    data = PipelineConfig(datasets=(DATASET,), data_dir="", stage="finetune", image_size=28, augment=False,
                          seq_len=112)
    policy = Policy(model, data, STATS)
    blank = np.zeros((28, 28, 3), np.uint8)
    policy.infer_batch([blank] * max_batch, ["warm up"] * max_batch)
    server = PolicyServer(policy, ServerConfig(port=0, max_message_mb=LIMIT_MB, max_batch=max_batch)).start()
    print(f"PORT {server.port}", flush=True)
    server.wait()


def _image(rng, side=64):
    return rng.integers(0, 256, (side, side, 3), dtype=np.uint8)


def malformed_frames(rng):
    """Ten kinds of bad frames, cycled: (kind, frame bytes or str, expected substring of the error reply)."""
    import msgpack
    from openpi_client import msgpack_numpy

    image = _image(rng)
    pack = msgpack_numpy.packb
    return [
        ("missing prompt", pack({"observation/image": image}), "lacks 'prompt'"),
        ("float image", pack({"observation/image": image.astype(np.float32), "prompt": "x"}), "dtype uint8"),
        ("2-D image", pack({"observation/image": image[..., 0], "prompt": "x"}), "shape [H, W, 3]"),
        ("bad motion", pack({"observation/image": image, "prompt": "x", "motion": "fly"}), "not a motion text"),
        ("empty prompt", pack({"observation/image": image, "prompt": " "}), "is empty"),
        ("not msgpack", b"\xc1\xc1\xc1" + rng.bytes(64), "not a msgpack frame"),
        ("text frame", "hello", "expected a binary"),
        ("not a map", msgpack.packb([1, 2, 3]), "must be a map"),
        ("short buffer", msgpack.packb({"observation/image": {b"__ndarray__": True, b"data": b"\x00" * 10,
                                                              b"dtype": "|u1", b"shape": [64, 64, 3]},
                                        "prompt": "x"}), "needs 12288 bytes"),
        ("over limit", pack({"observation/image": np.zeros((700, 700, 3), np.uint8), "prompt": "x"}),
         "larger than the server's limit"),
    ]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clients", type=int, default=8)
    parser.add_argument("--requests", type=int, default=40, help="valid requests per client")
    parser.add_argument("--bad-clients", type=int, default=2)
    parser.add_argument("--malformed", type=int, default=1000)
    parser.add_argument("--max-batch", type=int, default=1)
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args.max_batch)
        return 0

    import psutil
    import websockets.sync.client
    from openpi_client import msgpack_numpy
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    warnings.filterwarnings("ignore", message="connect\\(\\) must be used as a context manager")
    proc = subprocess.Popen([sys.executable, __file__, "--child", "--max-batch", str(args.max_batch)],
                            stdout=subprocess.PIPE, text=True)
    try:
        line = ""
        while not line.startswith("PORT"):
            line = proc.stdout.readline()
            if not line and proc.poll() is not None:
                raise SystemExit("server process exited before serving")
        port = int(line.split()[1])
        server = psutil.Process(proc.pid)
        rss = lambda: server.memory_info().rss / 2**20  # noqa: E731
        print(f"server pid {proc.pid} on port {port}; load average {os.getloadavg()[0]:.1f}; RSS {rss():.1f} MB")

        # warm-up: every kind of request once, so allocator pools and caches reach their working size
        rng = np.random.default_rng(0)
        warm = WebsocketClientPolicy(host="127.0.0.1", port=port)
        for i in range(20):  # both prompt shapes the clients send: plain and with a motion override
            warm.infer({"observation/image": _image(rng), "prompt": f"task 0 step {i}"}
                       | ({"motion": "move forward, close gripper"} if i % 2 else {}))
        bad_frames = malformed_frames(rng)
        with websockets.sync.client.connect(f"ws://127.0.0.1:{port}", max_size=None) as ws:
            ws.recv()
            for _ in range(3):
                for _, frame, _ in bad_frames:
                    ws.send(frame)
                    ws.recv()
        rss_warm = rss()
        samples = [rss_warm]
        stop = threading.Event()

        def sample():
            while not stop.is_set():
                samples.append(rss())
                time.sleep(0.2)

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()

        def valid_client(k):
            crng = np.random.default_rng(100 + k)
            client = WebsocketClientPolicy(host="127.0.0.1", port=port)
            latencies, ok = [], 0
            for i in range(args.requests):
                obs = {"observation/image": _image(crng), "prompt": f"task {k} step {i}"}
                if i % 4 == 3:
                    obs["motion"] = "move forward, close gripper"
                t0 = time.perf_counter()
                reply = client.infer(obs)
                latencies.append(time.perf_counter() - t0)
                ok += reply["actions"].shape == (1, 7) and reply["actions"].dtype == np.float32 and (
                    i % 4 != 3 or reply["motion"] == "move forward, close gripper")
            return ok, latencies

        def bad_client(k, count):
            answered = 0
            with websockets.sync.client.connect(f"ws://127.0.0.1:{port}", max_size=None) as ws:
                ws.recv()
                for i in range(count):
                    kind, frame, expect = bad_frames[(i + k) % len(bad_frames)]
                    ws.send(frame)
                    reply = ws.recv()
                    answered += isinstance(reply, str) and expect in reply
                ws.send(msgpack_numpy.packb({"observation/image": _image(rng), "prompt": "still there?"}))
                still = not isinstance(ws.recv(), str)
            return answered, still

        per_bad = [args.malformed // args.bad_clients + (k < args.malformed % args.bad_clients)
                   for k in range(args.bad_clients)]
        start = time.perf_counter()
        with concurrent.futures.ThreadPoolExecutor(args.clients + args.bad_clients) as pool:
            good = [pool.submit(valid_client, k) for k in range(args.clients)]
            bad = [pool.submit(bad_client, k, n) for k, n in enumerate(per_bad)]
            good, bad = [f.result() for f in good], [f.result() for f in bad]
        wall = time.perf_counter() - start
        stop.set()
        sampler.join()
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=10) as response:
            healthy = response.status == 200 and response.read() == b"OK\n"
        rss_end = rss()
        ok = sum(g[0] for g in good)
        latencies = sorted(x for g in good for x in g[1])
        answered = sum(b[0] for b in bad)
        total = args.clients * args.requests
        print(f"valid requests: {ok}/{total} answered correctly by {args.clients} concurrent openpi clients in "
              f"{wall:.1f} s ({total / wall:.1f} req/s); latency p50 {1e3 * statistics.median(latencies):.1f} ms, "
              f"p95 {1e3 * latencies[int(0.95 * (len(latencies) - 1))]:.1f} ms")
        print(f"malformed requests: {answered}/{args.malformed} answered with the expected error text by "
              f"{args.bad_clients} clients; their connections still served a valid request: "
              f"{all(b[1] for b in bad)}; /healthz after the run: {healthy}; server alive: {proc.poll() is None}")
        quarters = [samples[min(len(samples) - 1, int(q * (len(samples) - 1)))] for q in (0.25, 0.5, 0.75, 1.0)]
        print(f"server RSS: {rss_warm:.1f} MB after warm-up; at 25/50/75/100% of the run "
              f"{' / '.join(f'{q:.1f}' for q in quarters)} MB; peak {max(samples):.1f} MB; {rss_end:.1f} MB at the "
              f"end ({rss_end - rss_warm:+.1f} MB); load average {os.getloadavg()[0]:.1f}")
        passed = (ok == total and answered == args.malformed and all(b[1] for b in bad) and healthy
                  and proc.poll() is None and rss_end - rss_warm < 50)
        print("PASS" if passed else "FAIL")
        return 0 if passed else 1
    finally:
        proc.kill()
        proc.wait()


if __name__ == "__main__":
    raise SystemExit(main())
