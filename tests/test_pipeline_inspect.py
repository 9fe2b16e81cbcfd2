"""`motionvla data inspect`: decoded samples with the targets marked, and their images on disk."""

import re

from PIL import Image

from motionvla_jax import cli, motion
from motionvla_jax.data import fixtures, inspect_cli


def test_inspect_prints_marked_targets_and_writes_images(tmp_path, capsys):
    fixtures.write_fixture("viola", tmp_path / "data", num_episodes=2, seed=4)
    out = tmp_path / "out"
    code = cli.main(["data", "inspect", "viola", "--data-dir", str(tmp_path / "data"), "--stage", "pretrain",
                     "-n", "3", "--out-dir", str(out)])
    text = capsys.readouterr().out
    assert code == 0
    assert text.count("--- sample") == 3
    for i in range(3):
        with Image.open(out / f"viola_{i}.png") as image:
            assert image.size == (224, 224) and image.mode == "RGB"
    # pretrain: the only targets are the motion text and its <|im_end|>, exactly the printed motion code's text.
    codes = re.findall(r"= '([^']+)'\n", text)
    targets = re.findall(r"\[\[(.*?)\]\]", text, flags=re.S)
    assert len(codes) == 3 and targets == [piece for c in codes for piece in [c + "<|im_end|>"]]
    assert all(motion.text_to_code(c).shape == (6,) for c in codes)  # each printed code text is a valid motion text
    assert "user\nWhat action should the robot take to" in text


def test_inspect_unknown_dataset_is_a_one_line_error(tmp_path, capsys):
    code = cli.main(["data", "inspect", "no_such_dataset", "--data-dir", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2 and "no_such_dataset" in err and len(err.strip().splitlines()) == 1


def test_mark_targets_wraps_only_target_runs():
    class Chars:
        def decode(self, ids):
            return "".join(chr(i) for i in ids)

    runs = inspect_cli.decoded_runs(Chars(), [ord(c) for c in "abcde"], [False, True, True, False, True])
    assert runs == [("a", False), ("bc", True), ("d", False), ("e", True)]
    assert inspect_cli.mark_targets(runs) == "a[[bc]]d[[e]]"
