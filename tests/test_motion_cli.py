"""`motionvla motion label | plot | demo` end to end, through motionvla_jax.cli.main."""

import json

import numpy as np
import pytest

from motionvla_jax.cli import main
from motionvla_jax.motion import action_stats, codes_to_texts, label


def write_npz(path, steps=(30, 25), fps=None, **extra):
    rng = np.random.default_rng(0)
    actions = np.zeros((sum(steps), 7), dtype=np.float32)
    actions[:, 6] = 1.0
    actions[5:20, 0] = 0.01
    actions[35:50, 2] = -0.02
    actions[40:, 6] = 0.0
    actions[:, :3] += rng.normal(0, 1e-4, size=(len(actions), 3))
    fields = {"actions": actions, "episode_ends": np.cumsum(steps)}
    if fps is not None:
        fields["fps"] = np.float64(fps)
    fields.update(extra)
    np.savez(path, **fields)
    return actions


def read_jsonl(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_label_writes_one_line_per_step_and_a_summary(tmp_path, capsys):
    actions = write_npz(tmp_path / "in.npz", fps=10.0)
    assert main(["motion", "label", str(tmp_path / "in.npz"), "--out", str(tmp_path / "out.jsonl")]) == 0
    rows = read_jsonl(tmp_path / "out.jsonl")
    assert [(r["episode"], r["step"]) for r in rows] == [(0, t) for t in range(30)] + [(1, t) for t in range(25)]
    q01, q99 = action_stats(actions)
    want = codes_to_texts(label(actions[30:], 10.0, q01, q99))
    assert [r["motion"] for r in rows if r["episode"] == 1] == want
    assert "move down" in want and "close gripper" in " ".join(want)
    err = capsys.readouterr().err
    assert "2 episodes, 55 steps" in err and "mean segment length" in err and "label histogram" in err


def test_label_with_openvla_stats_and_fixed_threshold(tmp_path):
    actions = write_npz(tmp_path / "in.npz")
    q01, q99 = action_stats(actions)
    stats = {"a": {"action": {"q01": q01.tolist(), "q99": q99.tolist()}},
             "b": {"action": {"q01": (q01 * 2).tolist(), "q99": (q99 * 2).tolist()}}}
    (tmp_path / "stats.json").write_text(json.dumps(stats))
    out = tmp_path / "out.jsonl"
    args = ["motion", "label", str(tmp_path / "in.npz"), "--fps", "10", "--stats", str(tmp_path / "stats.json"),
            "--stats-key", "a", "--out", str(out)]
    assert main(args) == 0
    assert [r["motion"] for r in read_jsonl(out)][:30] == codes_to_texts(label(actions[:30], 10.0, q01, q99))
    (tmp_path / "plain.json").write_text(json.dumps({"q01": q01.tolist(), "q99": q99.tolist()}))
    assert main(args[:5] + ["--stats", str(tmp_path / "plain.json"), "--out", str(out)]) == 0
    assert main(args[:5] + ["--method", "fixed", "--threshold", "0.02", "--out", str(out)]) == 0
    assert read_jsonl(out)[10]["motion"] == "move forward"


@pytest.mark.parametrize(("fields", "extra_args", "message"), [
    ({"actions": np.zeros((4, 6))}, [], "in.npz, field 'actions': expected a numeric [N, 7] array"),
    ({"actions": np.where(np.arange(70).reshape(10, 7) == 45, np.nan, 0)[:, :7], "episode_ends": np.array([4, 10])},
     [], "in.npz, episode 1, step 2, field 'actions': value nan"),
    ({"actions": np.zeros((10, 7)), "episode_ends": np.array([4, 4, 10])}, [], "in.npz, episode 1, field "
     "'episode_ends': episode is empty"),
    ({"actions": np.zeros((10, 7)), "episode_ends": np.array([6, 4, 10])}, [], "episode 1, field 'episode_ends': "
     "episode ends at 4, before the previous end 6"),
    ({"actions": np.zeros((10, 7)), "episode_ends": np.array([4, 9])}, [], "the last end is 9 but 'actions' has 10"),
    ({"actions": np.zeros((10, 7)), "episode_ends": np.array([-2, 10])}, [], "episode 0, field 'episode_ends': "
     "episode ends at -2, before the previous end 0"),
    ({"actions": np.zeros((10, 7)), "episode_ends": np.array([4, 10]), "instructions": np.array(["a"])}, [],
     "in.npz, field 'instructions': 1 instructions for 2 episodes"),
    ({"actions": np.zeros((0, 7))}, [], "episode 0, field 'actions': the episode is empty"),
    ({"actions": np.zeros((10, 7))}, ["--fps", "0"], "--fps, field 'fps': the control frequency must be > 0"),
    ({"actions": np.zeros((10, 7))}, ["--fps", "-5"], "control frequency must be > 0"),
])
def test_bad_input_is_one_line_with_exit_code_2(tmp_path, capsys, fields, extra_args, message):
    np.savez(tmp_path / "in.npz", **fields)
    extra = extra_args or ["--fps", "10"]
    code = main(["motion", "label", str(tmp_path / "in.npz"), *extra, "--out", str(tmp_path / "o.jsonl")])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and message in err, err


def test_missing_fps_missing_file_and_ambiguous_stats(tmp_path, capsys):
    write_npz(tmp_path / "in.npz")
    out = ["--out", str(tmp_path / "o.jsonl")]
    assert main(["motion", "label", str(tmp_path / "in.npz"), *out]) == 2
    assert "no 'fps' field in the file; pass --fps" in capsys.readouterr().err
    assert main(["motion", "label", str(tmp_path / "nope.npz"), "--fps", "5", *out]) == 2
    assert "nope.npz: no such file" in capsys.readouterr().err
    (tmp_path / "s.json").write_text(json.dumps({"a": {"action": {}}, "b": {"action": {}}}))
    assert main(["motion", "label", str(tmp_path / "in.npz"), "--fps", "5", "--stats", str(tmp_path / "s.json"),
                 *out]) == 2
    assert "2 datasets (a, b); choose one with --stats-key" in capsys.readouterr().err


def test_plot_writes_a_png(tmp_path):
    write_npz(tmp_path / "in.npz", fps=10.0)
    assert main(["motion", "plot", str(tmp_path / "in.npz"), "--episode", "1", "--out", str(tmp_path / "p.png")]) == 0
    assert (tmp_path / "p.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["motion", "plot", str(tmp_path / "in.npz"), "--episode", "5", "--out", str(tmp_path / "q.png")]) == 2


def test_demo_labels_the_built_in_sample(tmp_path, capsys):
    assert main(["motion", "demo", "--out", str(tmp_path), "--plots", "1"]) == 0
    out = capsys.readouterr().out
    rows = read_jsonl(tmp_path / "labels.jsonl")
    data = np.load(__import__("importlib.resources").resources.files("motionvla_jax") / "assets" /
                   "metaworld_sample.npz")
    assert len(rows) == len(data["actions"]) and rows[-1]["episode"] == len(data["episode_ends"]) - 1
    assert (tmp_path / "episode_000.png").is_file() and not (tmp_path / "episode_001.png").exists()
    assert "labels:" in out and "plot:" in out and "label histogram" in out
