"""A MiniVLA-layout VLA checkpoint (Prismatic run dir: checkpoints/*.pt, config.json, dataset_statistics.json) built
from PyTorch reference modules, imported with `motionvla convert import-prismatic`, served with the policy server and
answered through the published openpi client; the 7 action tokens are the ones the PyTorch model picks greedily
among MiniVLA's action ids (151665..151920) for the same prompt and image."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_convert_prismatic import ODD, Reference, save_run

torch = pytest.importorskip("torch")
websocket_client_policy = pytest.importorskip("openpi_client.websocket_client_policy")
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")

DATASET = "libero_90"
# dataset_statistics.json as MiniVLA / OpenVLA write it (OpenVLA's get_dataset_statistics shape).
STATISTICS = {DATASET: {
    "action": {"mean": [0.0] * 7, "std": [0.3] * 7, "max": [1.0] * 6 + [1.0], "min": [-1.0] * 6 + [0.0],
               "q01": [-0.8, -0.7, -0.6, -0.2, -0.2, -0.3, 0.0], "q99": [0.8, 0.7, 0.6, 0.2, 0.2, 0.3, 1.0],
               "mask": [True] * 6 + [False]},
    "proprio": {"mean": [0.0] * 8, "std": [1.0] * 8, "max": [1.0] * 8, "min": [-1.0] * 8, "q01": [-1.0] * 8,
                "q99": [1.0] * 8},
    "num_transitions": 1000, "num_trajectories": 10}}


def greedy_actions(ref: Reference, image: np.ndarray, prompt: np.ndarray) -> list[int]:
    """7 greedy steps of the PyTorch model restricted to the action ids, as MiniVLA decodes."""
    ids = list(prompt)
    for _ in range(7):
        logits = ref.forward(image[None], np.asarray([ids], np.int32))["logits"][0, -1]
        ids.append(151665 + int(np.argmax(logits[151665:151921])))
    return ids[len(prompt):]


def test_minivla_checkpoint_is_imported_served_and_answers_the_openpi_client(tmp_path, capsys):
    from motionvla_jax import cli
    from motionvla_jax.policy import Policy
    from motionvla_jax.policy.server import PolicyServer, ServerConfig

    ref = Reference(seed=21, **ODD[0])
    config = {"vla": {"vla_id": "tiny-minivla", "base_vlm": "prism-qwen25-extra-dinosiglip-224px+0_5b"}}
    run = save_run(tmp_path / "minivla-run", ref.checkpoint(), config=config, statistics=STATISTICS)
    heads = ",".join(f"{k}={v}" for k, v in ref.heads.items())  # tiny sizes: not the base VLM's published heads
    capsys.readouterr()
    assert cli.main(["convert", "import-prismatic", str(run), "--out", str(tmp_path / "imported"),
                     "--heads", heads]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["layout"] == "prismatic" and summary["datasets"] == [DATASET]
    assert summary["action_ids"] == [151665, 151920]

    policy = Policy.from_checkpoint(str(tmp_path / "imported"))
    assert policy.stage == "action_only" and policy.unnorm_key == DATASET
    image = np.random.default_rng(0).integers(0, 256, (28, 28, 3), dtype=np.uint8)
    instruction = "put the bowl on the plate"
    with PolicyServer(policy, ServerConfig(port=0)) as server:
        client = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=server.port)
        assert client.get_server_metadata()["unnorm_key"] == DATASET
        reply = client.infer({"observation/image": image, "prompt": instruction})
    expected = policy.infer(image, instruction)
    assert reply["actions"].shape == (1, 7)
    np.testing.assert_array_equal(reply["actions"][0], expected.action)
    torch_ids = greedy_actions(ref, policy.prepare_image(image), policy.checked_prompt(instruction))
    assert expected.action_ids.tolist() == torch_ids
    assert np.all(expected.action[:6] >= -0.8) and np.all(expected.action[:6] <= 0.8)  # de-normalized by q01/q99
