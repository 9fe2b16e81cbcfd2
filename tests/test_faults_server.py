"""The policy server's faults (docs/faults.md): an address it cannot bind is one line at once, a client blocked in its
simulator is not dropped by the keepalive, a request of another robot is refused, and the metadata frame says what
the training observation was. Clients are the published openpi-client; the faults are built here."""

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from test_policy import DATASET, STATS, data_config, tiny_vla

from motionvla_jax import cli
from motionvla_jax.data import fixtures
from motionvla_jax.policy import Policy
from motionvla_jax.policy.server import ERROR_PREFIX, PolicyServer, ServerAddressError, ServerConfig
from motionvla_jax.train import data_facts

websocket_client_policy = pytest.importorskip("openpi_client.websocket_client_policy")
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")

STATE_STATS = {**STATS[DATASET], "state": {"q01": [-1.0] * 8, "q99": [1.0] * 8, "mask": [True] * 8}}
TWO = {DATASET: STATE_STATS, "jaco_play": STATS[DATASET]}


@pytest.fixture(scope="module")
def facts(tmp_path_factory):
    """What a training run records of the LIBERO fixture (train.data_facts), from the data themselves."""
    root = tmp_path_factory.mktemp("facts")
    fixtures.write_fixture(DATASET, root, num_episodes=1, seed=0, num_steps=(5, 5))
    return {DATASET: data_facts.dataset_facts(DATASET, str(root))}


@pytest.fixture(scope="module")
def server(facts):
    policy = Policy(tiny_vla(), data_config(), TWO, unnorm_key=DATASET, observation=facts)
    with PolicyServer(policy, ServerConfig(port=0)) as running:
        yield running


def _busy_port():
    holder = socket.socket()
    holder.bind(("127.0.0.1", 0))
    holder.listen()
    return holder, holder.getsockname()[1]


def test_an_address_that_cannot_be_bound_is_one_line_at_once(capsys):
    holder, port = _busy_port()
    with holder:
        for argv, names in ((["--host", "no-such-host.invalid", "--port", "8000"], ("no-such-host.invalid:8000",
                                                                                   "does not resolve")),
                            (["--port", str(port)], (f"127.0.0.1:{port}", "Address already in use", "--port"))):
            start = time.monotonic()
            code = cli.main(["serve", "--checkpoint", "/nonexistent/run", *argv])  # refused before it is loaded
            err = capsys.readouterr().err
            lines = [line for line in err.splitlines() if ": error: " in line]
            assert code == 2 and len(lines) == 1 and "Traceback" not in err, err
            assert all(name in lines[0] for name in names), lines[0]
            assert time.monotonic() - start < 10
        # The port taken after the check: the server itself says so at once, not "did not start within 60 s".
        policy = Policy(tiny_vla(), data_config(), STATS)
        start = time.monotonic()
        with pytest.raises(ServerAddressError, match=f"ws://127.0.0.1:{port}: Address already in use"):
            PolicyServer(policy, ServerConfig(port=port)).start(timeout=60)
        assert time.monotonic() - start < 10


CLIENT = textwrap.dedent("""
    import sys
    import numpy as np
    from openpi_client.websocket_client_policy import WebsocketClientPolicy
    client = WebsocketClientPolicy(host="127.0.0.1", port=int(sys.argv[1]))
    print("connected", flush=True)
    sys.stdin.readline()  # the parent stops this process here (a simulator building its environment)
    try:
        reply = client.infer({"observation/image": np.zeros((32, 32, 3), np.uint8), "prompt": "pick up the bowl"})
        print("actions", reply["actions"].shape, flush=True)
    except Exception as err:
        print("dropped", type(err).__name__, err, flush=True)
""")


def test_a_client_blocked_in_its_simulator_is_not_dropped(server):
    """Each client connects, then is stopped (SIGSTOP: it cannot answer pings, like a process holding the GIL in
    MuJoCo), then asks for an action. With pings every second (what the old 20 s keepalive did, faster) the server
    drops it with 1011; with the default (no keepalive) it is served."""
    pinging = PolicyServer(server.policy, ServerConfig(port=0, keepalive_s=1.0)).start()
    try:
        clients = {name: subprocess.Popen([sys.executable, "-c", CLIENT, str(s.port)], stdin=subprocess.PIPE,
                                          stdout=subprocess.PIPE, text=True, env={**os.environ, "JAX_PLATFORMS": "cpu"})
                   for name, s in (("default", server), ("pinging", pinging))}
        for proc in clients.values():
            assert proc.stdout.readline().strip() == "connected"
            proc.send_signal(signal.SIGSTOP)
        time.sleep(4.0)
        out = {}
        for name, proc in clients.items():
            proc.send_signal(signal.SIGCONT)
            out[name], _ = proc.communicate("go\n", timeout=60)
    finally:
        pinging.stop()
    assert "actions (1, 7)" in out["default"], out
    # the server closed it (1011 keepalive ping timeout; the stopped client missed the close frame itself)
    assert "dropped ConnectionClosed" in out["pinging"], out


def test_a_request_of_another_robot_is_refused_and_the_connection_keeps_serving(server):
    client = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=server.port)
    image = np.zeros((32, 32, 3), np.uint8)
    obs = {"observation/image": image, "prompt": "pick up the bowl"}
    cases = [({**obs, "unnorm_key": "metaworld_v3"}, ["'metaworld_v3'", DATASET, "jaco_play"]),
             ({**obs, "unnorm_key": "jaco_play"}, ["'jaco_play'", "--unnorm-key jaco_play"]),
             ({**obs, "unnorm_key": 3}, ["must be a dataset name"]),
             ({**obs, "observation/state": np.zeros(7, np.float32)}, ["has 7 values", "8-D", DATASET])]
    for request, names in cases:
        with pytest.raises(RuntimeError) as err:
            client.infer(request)
        assert ERROR_PREFIX in str(err.value) and all(n in str(err.value) for n in names), str(err.value)
    served = client.infer({**obs, "unnorm_key": DATASET, "observation/state": np.zeros(8, np.float32)})
    assert served["actions"].shape == (1, 7)


def test_the_metadata_frame_says_what_the_training_observation_was(server, facts):
    meta = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=server.port).get_server_metadata()
    seen = meta["observation"]
    assert seen["dataset"] == DATASET and seen["recorded"]
    # Read from the stored frames: the fixture writes 256 px JPEGs at quality 90 (data.fixtures.encode_jpeg).
    assert seen["render_size"] == [256, 256] and seen["encoding"] == "jpeg" and seen["jpeg_quality"] == 90
    assert seen["camera"] == "observation/image" and seen["state_dim"] == 8
    assert seen["flipped"] is True and seen["episode_max_steps"] == 220
    assert "-sign(2 * action[6] - 1)" in seen["action_to_env"]["gripper"]
    assert "resize" in seen["server_preprocessing"] and "28 px" in seen["server_preprocessing"]
    json.dumps(meta)  # plain JSON types only
    # A policy without recorded facts (an older checkpoint) says so instead of guessing.
    bare = Policy(tiny_vla(), data_config(), STATS).metadata["observation"]
    assert bare["recorded"] is False and bare["render_size"] is None and bare["flipped"] is True


def test_jpeg_quality_is_read_from_the_quantization_tables():
    import io

    from PIL import Image

    for quality in (50, 75, 90, 95):
        buffer = io.BytesIO()
        Image.fromarray(np.random.default_rng(0).integers(0, 256, (16, 24, 3), np.uint8)).save(
            buffer, format="JPEG", quality=quality)
        facts = data_facts.image_facts(buffer.getvalue())
        assert facts == {"render_size": [16, 24], "encoding": "jpeg", "jpeg_quality": quality}


def test_metaworld_conventions_match_the_simulator():
    from motionvla_jax.policy import observation
    from motionvla_jax.sim import metaworld_env as mw

    assert observation.METAWORLD_SUBSTEPS == mw.SUBSTEPS
    assert observation.METAWORLD_ACTION_SCALE_M == mw.ACTION_SCALE_M
    assert observation.METAWORLD_MAX_POLICY_STEPS == mw.MAX_POLICY_STEPS
    # The documented mapping is the simulator's: command_from_action of a 7-D action.
    action = np.array([0.02, -0.01, 0.03, 0.0, 0.0, 0.0, 1.0])
    command = mw.command_from_action(action)
    expected = np.clip(np.array([-action[1], action[0], action[2]]) / (mw.SUBSTEPS * mw.ACTION_SCALE_M), -1, 1)
    np.testing.assert_allclose(command[:3], expected)
    assert command[3] == -1.0
    env = observation.environment("metaworld_v3", {"generation": {"camera": {"name": "corner"}}})
    assert env["flipped"] is True and env["episode_max_steps"] == 63
    assert observation.environment("metaworld_v3", {})["flipped"] is False
