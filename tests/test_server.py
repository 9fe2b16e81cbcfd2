"""The policy server driven by the published openpi-client (0.1.2, installed with --no-deps next to numpy 2)."""

import concurrent.futures
import threading
import urllib.error
import urllib.request

import msgpack
import numpy as np
import pytest
from test_policy import STATS, data_config, tiny_vla

from motionvla_jax.policy import Policy
from motionvla_jax.policy import wire
from motionvla_jax.policy.grammar import motion_texts
from motionvla_jax.policy.server import ERROR_PREFIX, PolicyServer, ServerConfig

websocket_client_policy = pytest.importorskip("openpi_client.websocket_client_policy")
msgpack_numpy = pytest.importorskip("openpi_client.msgpack_numpy")
# openpi-client 0.1.2 calls websockets' sync connect() outside a context manager; websockets >= 15 warns about it.
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")


@pytest.fixture(scope="module")
def policy():
    return Policy(tiny_vla(), data_config(), STATS)


@pytest.fixture(scope="module")
def server(policy):
    with PolicyServer(policy, ServerConfig(port=0, max_message_mb=0.25)) as running:
        yield running


def _client(server):
    return websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=server.port)


def _obs(seed, **extra):
    image = np.random.default_rng(seed).integers(0, 256, (32, 32, 3), dtype=np.uint8)
    return {"observation/image": image, "prompt": "pick up the black bowl", **extra}


def test_openpi_client_gets_metadata_and_the_policys_actions(server, policy):
    client = _client(server)
    meta = client.get_server_metadata()
    assert meta == msgpack_numpy.unpackb(msgpack_numpy.packb(policy.metadata))
    assert meta["image_size"] == 28 and meta["unnorm_key"] == "libero_spatial_no_noops" and meta["generates_motion"]
    for seed in range(2):
        obs = _obs(seed, **{"observation/state": np.zeros(8, np.float32),
                            "observation/wrist_image": np.zeros((8, 8, 3), np.uint8)})
        reply = client.infer(obs)
        expected = policy.infer(obs["observation/image"], obs["prompt"])
        assert reply["actions"].dtype == np.float32 and reply["actions"].shape == (1, 7)
        np.testing.assert_array_equal(reply["actions"][0], expected.action)
        assert reply["motion"] == expected.motion and reply["motion"] in set(motion_texts())
        assert {"infer_ms", "prev_total_ms", "preprocess_ms", "queue_ms"} <= set(reply["server_timing"])
    assert reply["server_timing"]["prev_total_ms"] > 0
    steer = client.infer(_obs(0, motion="move left, open gripper"))
    assert steer["motion"] == "move left, open gripper"
    np.testing.assert_array_equal(
        steer["actions"][0], policy.infer(_obs(0)["observation/image"], _obs(0)["prompt"],
                                          motion="move left, open gripper").action)


def test_malformed_requests_get_one_line_and_the_connection_keeps_serving(server):
    client = _client(server)
    image = _obs(0)["observation/image"]
    cases = [
        ({"prompt": "x"}, "lacks 'observation/image'"),
        ({"observation/image": image}, "lacks 'prompt'"),
        ({"observation/image": image.astype(np.float32), "prompt": "x"}, "must have dtype uint8, got float32"),
        ({"observation/image": image[..., 0], "prompt": "x"}, r"must have shape \[H, W, 3\], got \[32, 32\]"),
        ({"observation/image": image, "prompt": 3}, "'prompt' must be a str"),
        ({"observation/image": image, "prompt": "  "}, "'prompt' is empty"),
        ({**_obs(0), "motion": "fly away"}, "motion: not a motion text"),
        ({**_obs(0), "observation/state": np.zeros((2, 2))}, "1-D numeric"),
        ({"observation/image": np.zeros((400, 400, 3), np.uint8), "prompt": "x"}, "larger than the server's limit"),
    ]
    for obs, match in cases:
        with pytest.raises(RuntimeError, match=match):
            client.infer(obs)
    raw = client._ws  # the client's own connection: frames its packer would never write
    for frame, match in [(b"\xc1\x00garbage", "not a msgpack frame"), ("text", "expected a binary"),
                         (msgpack.packb([1, 2]), "must be a map"),
                         (msgpack.packb({"observation/image": {b"__ndarray__": True, b"data": b"12", b"dtype": "<u1",
                                                               b"shape": [32, 32, 3]}, "prompt": "x"}), "needs 3072"),
                         (msgpack.packb({"observation/image": {b"__ndarray__": True, b"data": b"", b"dtype": "|O",
                                                               b"shape": [0]}, "prompt": "x"}), "not allowed")]:
        raw.send(frame)
        answer = raw.recv()
        assert isinstance(answer, str) and answer.startswith(ERROR_PREFIX)
        assert match in answer, answer
    assert client.infer(_obs(1))["actions"].shape == (1, 7)  # still serving this very connection


def test_several_clients_at_once_and_an_oversized_frame_drops_only_its_sender(server, policy):
    expected = {s: policy.infer(_obs(s)["observation/image"], _obs(s)["prompt"]).action for s in range(4)}
    barrier = threading.Barrier(4)

    def run(seed):
        client = _client(server)
        barrier.wait()
        return [client.infer(_obs(seed))["actions"][0] for _ in range(3)]

    with concurrent.futures.ThreadPoolExecutor(4) as pool:
        results = list(pool.map(run, range(4)))
    for seed, actions in enumerate(results):
        for action in actions:
            np.testing.assert_array_equal(action, expected[seed])
    big = _client(server)
    other = _client(server)
    with pytest.raises(Exception, match="1009|too big"):  # 4x the limit is never read: websockets closes with 1009
        big.infer({"observation/image": np.zeros((1024, 1024, 3), np.uint8), "prompt": "x"})
    assert other.infer(_obs(2))["actions"].shape == (1, 7)


def test_healthz_and_plain_http(server):
    with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/healthz", timeout=10) as response:
        assert response.status == 200 and response.read() == b"OK\n"
    with pytest.raises(urllib.error.HTTPError, match="404"):
        urllib.request.urlopen(f"http://127.0.0.1:{server.port}/", timeout=10)


def test_wire_format_matches_openpi_both_ways():
    obj = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.int64(3), "c": "x", "d": [np.uint8(1)]}
    ours, theirs = wire.unpackb(msgpack_numpy.packb(obj)), msgpack_numpy.unpackb(wire.packb(obj))
    for decoded in (ours, theirs):
        np.testing.assert_array_equal(decoded["a"], obj["a"])
        assert decoded["a"].dtype == np.float32 and decoded["b"] == 3 and decoded["b"].dtype == np.int64
        assert decoded["c"] == "x" and decoded["d"][0].dtype == np.uint8
    assert wire.packb(obj) == msgpack_numpy.packb(obj)
    with pytest.raises(wire.WireError, match="unsupported dtype"):
        wire.packb({"z": np.zeros(2, complex)})


def test_requests_waiting_together_are_batched_up_to_max_batch(policy, monkeypatch):
    """``max_batch > 1``: requests that wait while the model is busy run as one batch (the policy is called twice
    for three requests here), and each client still gets exactly its own answer. Each request's prompt is checked
    once (``Policy.prepare``), not again when the batch runs."""
    import time

    real, calls, busy = policy.infer_prepared, [], threading.Event()
    real_prompt, prompts = policy.inputs.checked_prompt, []
    with PolicyServer(policy, ServerConfig(port=0, max_batch=3)) as running:
        def infer_prepared(rows, *args, **kwargs):
            calls.append(len(rows))
            if len(calls) == 1:  # the first request holds the model until the other two wait in the queue
                busy.set()
                deadline = time.monotonic() + 120
                while running._queue.qsize() < 2 and time.monotonic() < deadline:
                    time.sleep(0.01)
            return real(rows, *args, **kwargs)

        def checked_prompt(instruction, *args, **kwargs):
            prompts.append(instruction)
            return real_prompt(instruction, *args, **kwargs)

        monkeypatch.setattr(policy, "infer_prepared", infer_prepared)
        monkeypatch.setattr(policy.inputs, "checked_prompt", checked_prompt)
        clients = [_client(running) for _ in range(3)]
        with concurrent.futures.ThreadPoolExecutor(3) as pool:
            first = pool.submit(clients[0].infer, _obs(0))
            assert busy.wait(120)
            rest = [pool.submit(clients[i].infer, _obs(i)) for i in (1, 2)]
            replies = [first.result(120)] + [f.result(120) for f in rest]
    monkeypatch.undo()
    assert calls == [3, 3]  # two model calls, each padded to the one batch shape of max_batch rows
    assert sorted(prompts) == sorted(_obs(i)["prompt"] for i in range(3))  # one check per request
    for seed, reply in enumerate(replies):
        expected = policy.infer(_obs(seed)["observation/image"], _obs(seed)["prompt"])
        np.testing.assert_array_equal(reply["actions"][0], expected.action)
        assert reply["motion"] == expected.motion
