"""From a real training run to a served policy: train() 2 steps on a fixture, Policy.from_checkpoint, `motionvla serve`
argument path with the openpi client, and `motionvla analyze embeddings --compare` / `analyze motion` on it."""

import dataclasses
import json
import urllib.request

import numpy as np
import pytest

from motionvla_jax.cli import build_parser, main
from motionvla_jax.data import fixtures
from motionvla_jax.policy import Policy
from motionvla_jax.policy.cli import start_server
from motionvla_jax.policy.grammar import motion_texts
from motionvla_jax.train import presets
from motionvla_jax.train.loop import train

websocket_client_policy = pytest.importorskip("openpi_client.websocket_client_policy")
pytestmark = [pytest.mark.slow,  # the train() compile dominates: ~60 s of CPU time
              pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")]
DATASET = "libero_spatial_no_noops"


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("rlds")
    fixtures.write_fixture(DATASET, root, num_episodes=2, seed=0, num_steps=(8, 10))
    base = presets.get("tiny-finetune-libero_spatial")
    config = base.replace(data=dataclasses.replace(base.data, data_dir=str(root)), steps=2,
                          checkpoint=dataclasses.replace(base.checkpoint, every=2),
                          log=dataclasses.replace(base.log, progress=False, tensorboard=False))
    out = tmp_path_factory.mktemp("run")
    train(config, str(out))
    return out, root


@pytest.fixture(scope="module")
def workdir(run):
    return run[0]


def test_trained_checkpoint_serves_through_the_cli_path(workdir):
    policy = Policy.from_checkpoint(str(workdir))
    assert policy.step == 2 and policy.metadata["config_name"] == "tiny-finetune-libero_spatial"
    assert policy.unnorm_key == DATASET and policy.stage == "finetune"
    image = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    result = policy.infer(image, "put the bowl on the plate")
    assert result.motion in set(motion_texts()) and result.action.shape == (7,)
    args = build_parser("serve").parse_args(["serve", "--checkpoint", str(workdir / "checkpoints" / "2"),
                                             "--port", "0"])
    server = start_server(args)
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/healthz", timeout=10) as response:
            assert response.read() == b"OK\n"
        client = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=server.port)
        meta = client.get_server_metadata()
        assert meta["step"] == 2 and meta["unnorm_keys"] == [DATASET] and meta["control_hz"] == 20.0
        reply = client.infer({"observation/image": image, "prompt": "put the bowl on the plate"})
        np.testing.assert_array_equal(reply["actions"][0], result.action)
        assert reply["motion"] == result.motion
    finally:
        server.stop()


def test_analyze_embeddings_cli_compares_two_checkpoints(workdir, tmp_path, capsys):
    out = tmp_path / "fig3.png"
    assert main(["analyze", "embeddings", "--checkpoint", str(workdir), "--compare", str(workdir),
                 "--out", str(out), "--num-ordinary", "200"]) == 0
    summary = json.loads(out.with_suffix(".json").read_text())
    assert len(summary) == 2 and summary[0]["gap"] == pytest.approx(summary[1]["gap"])
    assert summary[0]["counts"] == {"ordinary": 200, "motion": 25, "action": 256}
    assert "gap" in capsys.readouterr().out and out.stat().st_size > 10_000
    assert main(["analyze", "embeddings", "--checkpoint", str(tmp_path / "none"), "--out", str(out)]) == 2


def test_analyze_motion_cli_reports_accuracy_and_l1(run, tmp_path, capsys):
    workdir, data_dir = run
    out = tmp_path / "motion.json"
    assert main(["analyze", "motion", "--checkpoint", str(workdir), "--data-dir", str(data_dir), "--split", "train",
                 "--max-samples", "3", "--batch-size", "1", "--out", str(out)]) == 0
    (report,) = json.loads(out.read_text())
    assert report["dataset"] == DATASET and report["samples"] == 3 and 0.0 <= report["exact"] <= 1.0
    assert set(report["per_part"]) == {"x", "y", "z", "tilt", "rotate", "gripper"}
    assert report["action_l1"] > 0 and report["oracle_action_l1"] > 0
    assert "motion exact" in capsys.readouterr().out and out.with_suffix(".png").exists()
