"""The README's "Common tasks" block runs as written: every `motionvla ...` line, in order, in a fresh directory
that holds what a fresh clone holds (the package with its bundled Meta-World sample); the block makes everything
else it uses itself (a tiny dataset, a tiny random Hugging Face checkpoint), and `.gitignore` covers what it leaves.
"""

import fnmatch
import os
import re
import shlex
import sys
from pathlib import Path

from motionvla_jax import cli

ROOT = Path(__file__).resolve().parents[1]


def _section(title: str) -> str:
    return (ROOT / "README.md").read_text().split(f"## {title}", 1)[1].split("\n## ", 1)[0]


def readme_tasks() -> list[list[str]]:
    """The command lines of the bash block under "## Common tasks" (comments dropped, continuations joined)."""
    block = re.search(r"```bash\n(.*?)```", _section("Common tasks"), flags=re.S).group(1)
    block = block.replace("\\\n", " ")
    return [words for line in block.splitlines() if (words := shlex.split(line, comments=True))]


def test_the_readme_names_the_sample_and_the_path_setup():
    tasks = readme_tasks()
    assert tasks[0] == ["source", ".venv/bin/activate"]
    # the venv sourced is the one both install commands of "Two commands" create, with the script in it
    installs = re.findall(r"```bash\n(.*?)```", _section("Two commands"), flags=re.S)
    assert len(installs) == 2 and all(cmd.startswith("python3 -m venv .venv && ") for cmd in installs)
    assert (Path(sys.executable).parent / "motionvla").is_file(), "the motionvla script sits beside the interpreter"
    assert all(words[0] == "motionvla" for words in tasks[1:])
    assert any("motionvla_jax/assets/metaworld_sample.npz" in words for words in tasks)
    assert (ROOT / "motionvla_jax" / "assets" / "metaworld_sample.npz").is_file()
    # label and plot treat statistics the same way (both from the file, or both from --stats)
    motion = [words for words in tasks if words[1] == "motion"]
    assert len({"--stats" in words for words in motion}) == 1
    # the checkpoint converted is one the block writes itself, not one the reader must bring
    made = {words[3] for words in tasks if words[1:3] == ["convert", "tiny-hf"]}
    used = {words[3] for words in tasks if words[1:3] in (["convert", "import-hf"], ["convert", "verify"])}
    assert used and used <= made


def _ignored(name: str, is_dir: bool) -> bool:
    """Whether the top-level entry ``name`` of the repository is ignored by ``.gitignore`` (its plain patterns:
    ``/name``, ``name/``, globs; no negations are used there)."""
    for line in (ROOT / ".gitignore").read_text().splitlines():
        pattern = line.strip()
        if not pattern or pattern.startswith(("#", "!")):
            continue
        dir_only = pattern.endswith("/")
        if fnmatch.fnmatch(name, pattern.strip("/")) and (is_dir or not dir_only):
            return True
    return False


def test_every_common_task_runs_as_written(tmp_path, monkeypatch, capsys):
    (tmp_path / "motionvla_jax").symlink_to(ROOT / "motionvla_jax", target_is_directory=True)  # a fresh clone's tree
    monkeypatch.chdir(tmp_path)
    for words in readme_tasks():
        if words[0] == "source":
            continue  # the path setup, checked above; the commands run in this process
        code = cli.main(words[1:])
        captured = capsys.readouterr()
        assert code == 0, f"{shlex.join(words)} exited {code}:\n{captured.err[-2000:]}"
        assert "Traceback" not in captured.err
    for output in ("labels.jsonl", "episode3.png", "dataset_statistics.json", "inspect_out/jaco_play_0.png",
                   "ckpt/qwen/model_config.json", "rlds_ar/jaco_play/0.1.0/dataset_info.json",
                   "tiny_qwen/config.json"):
        assert os.path.getsize(tmp_path / output) > 0, output
    left = sorted(p.name for p in tmp_path.iterdir() if p.name != "motionvla_jax")
    assert left and not [name for name in left if not _ignored(name, (tmp_path / name).is_dir())], left


def test_the_gitignore_check_itself_tells_ignored_from_not():
    assert _ignored("labels.jsonl", False) and _ignored("rlds", True) and _ignored("x.egg-info", True)
    assert not _ignored("README.md", False) and not _ignored("motionvla_jax", True)
