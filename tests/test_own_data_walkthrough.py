"""docs/own_data.md's worked example runs as written: a LeRobot v3 dataset of "your own robot" in the documented
layout with the documented declaration; then every `motionvla` line of the example in order (declare + stats,
inspect, finetune, LoRA finetune from it, offline check, serve), and the robot side through the jax-free client.
Runs are shortened to 2 steps; `BASE_WORKDIR` is step 3's run. This is the issue's "done when" path end to end."""

import json
import re
import shlex
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("av")
pytest.importorskip("pyarrow")

from test_lerobot import NAME, write_lerobot  # noqa: E402

from motionvla_jax import cli  # noqa: E402
from motionvla_jax.data import declared  # noqa: E402

DOC = Path(__file__).resolve().parents[1] / "docs" / "own_data.md"


def _doc():
    text = DOC.read_text()
    declaration = json.loads(re.search(r"## The declaration\n\n```json\n(.*?)```", text, flags=re.S).group(1))
    example = text.split("## Worked example", 1)[1].split("\n## ", 1)[0]
    commands = []
    for block in re.findall(r"```\n(.*?)```", example, flags=re.S):
        block = block.replace("\\\n", " ")
        commands += [shlex.split(line) for line in block.splitlines() if line.strip().startswith("motionvla ")]
    return declaration, commands


def test_the_worked_example_runs_as_written(tmp_path, monkeypatch, capsys):
    from motionvla_client.adapter import ServerPolicy

    from motionvla_jax.policy.cli import start_server

    declaration, commands = _doc()
    assert declaration["name"] == NAME and declaration["format"] == "lerobot"
    assert [c[1] for c in commands] == ["data", "data", "train", "train", "analyze", "serve"]
    data = tmp_path / "D"
    data.mkdir()
    write_lerobot(data, np.random.default_rng(0))
    (data / NAME / declared.DECLARATION_FILE).write_text(json.dumps(declaration))  # the doc's, not the fixture's
    monkeypatch.chdir(tmp_path)
    for words in commands:
        words = ["W" if w == "BASE_WORKDIR" else w for w in words[1:]]
        if words[0] == "train":
            words += ["--steps", "2", "--checkpoint.every", "2", "--log.no-tensorboard", "--log.no-progress"]
        if words[0] == "serve":
            args = cli.build_parser("serve").parse_args(words)
            args.port = 0
            server = start_server(args)
            try:
                client = ServerPolicy("127.0.0.1", server.port)
                frame = np.full((48, 40, 3), 90, np.uint8)
                reply = client.infer(frame, "pick up the cube")
                client.close()
            finally:
                server.stop()
            assert reply.action.shape == (7,) and np.all(np.isfinite(reply.action)) and 0.0 <= reply.action[6] <= 1.0
            continue
        code = cli.main(words)
        out = capsys.readouterr()
        assert code == 0, f"{' '.join(words)}: {out.err[-2000:]}"
    stats = json.loads((data / NAME / "dataset_statistics.json").read_text())
    assert set(stats[NAME]) >= {"action", "num_transitions"}
    assert any(Path("inspect_out").iterdir())
    lora = json.loads(Path("W_LORA/config.json").read_text())
    assert lora["lora"]["enabled"] and lora["init"]["checkpoint"] == "W"
    report = json.loads(Path("motion.json").read_text())
    assert report and "exact" in json.dumps(report)
