"""The README's "Common tasks" block runs as written: every `motionvla ...` line, in order, in a fresh directory
that holds what a fresh clone holds (the package with its bundled Meta-World sample) plus the one thing the README
says the user brings: a local Hugging Face checkpoint directory (here a tiny random Qwen2 saved by transformers).
"""

import os
import re
import shlex
from pathlib import Path

import pytest

from motionvla_jax import cli

ROOT = Path(__file__).resolve().parents[1]


def readme_tasks() -> list[list[str]]:
    """The command lines of the bash block under "## Common tasks" (comments dropped, continuations joined)."""
    text = (ROOT / "README.md").read_text()
    section = text.split("## Common tasks", 1)[1].split("\n## ", 1)[0]
    block = re.search(r"```bash\n(.*?)```", section, flags=re.S).group(1)
    block = block.replace("\\\n", " ")
    return [words for line in block.splitlines() if (words := shlex.split(line, comments=True))]


def test_the_readme_names_the_sample_and_the_path_setup():
    tasks = readme_tasks()
    assert tasks[0] == ["source", ".venv/bin/activate"]
    assert all(words[0] == "motionvla" for words in tasks[1:])
    assert any("motionvla_jax/assets/metaworld_sample.npz" in words for words in tasks)
    assert (ROOT / "motionvla_jax" / "assets" / "metaworld_sample.npz").is_file()
    # label and plot treat statistics the same way (both from the file, or both from --stats)
    motion = [words for words in tasks if words[1] == "motion"]
    assert len({"--stats" in words for words in motion}) == 1


def _tiny_qwen(path: Path) -> None:
    torch = pytest.importorskip("torch")
    transformers = pytest.importorskip("transformers")
    torch.manual_seed(0)
    config = transformers.Qwen2Config(vocab_size=256, hidden_size=32, intermediate_size=48, num_hidden_layers=1,
                                      num_attention_heads=2, num_key_value_heads=1, attn_implementation="eager")
    transformers.Qwen2ForCausalLM(config).eval().save_pretrained(path)


def test_every_common_task_runs_as_written(tmp_path, monkeypatch, capsys):
    (tmp_path / "motionvla_jax").symlink_to(ROOT / "motionvla_jax", target_is_directory=True)  # a fresh clone's tree
    tasks = readme_tasks()
    for words in tasks:
        hf_dirs = [w for w in words[3:4] if words[1:3] == ["convert", "import-hf"]]
        for hf_dir in hf_dirs:
            _tiny_qwen(tmp_path / hf_dir)
    monkeypatch.chdir(tmp_path)
    for words in tasks:
        if words[0] == "source":
            assert (ROOT / words[1]).exists() or not (ROOT / ".venv").exists()
            continue
        code = cli.main(words[1:])
        captured = capsys.readouterr()
        assert code == 0, f"{shlex.join(words)} exited {code}:\n{captured.err[-2000:]}"
        assert "Traceback" not in captured.err
    for output in ("labels.jsonl", "episode3.png", "dataset_statistics.json", "inspect_out/jaco_play_0.png",
                   "ckpt/qwen/model_config.json", "rlds_ar/jaco_play/0.1.0/dataset_info.json"):
        assert os.path.getsize(tmp_path / output) > 0, output
