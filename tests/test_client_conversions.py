"""Unit tests of the evaluation clients' pure pieces: intervals, rotations, gripper maps, images, tables, resume.

No simulator and no server here (tests/test_eval_libero.py drives the real ones); everything runs in well under a
second except the subprocess import check.
"""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from motionvla_client import libero, results, rotations, simpler, stats
from motionvla_client.adapter import LocalPolicy, _check_action, parse_address
from motionvla_client.errors import EvalError, ServerError
from motionvla_client.images import jpeg_roundtrip, resize_square, rotate180


# --- intervals -------------------------------------------------------------------------------------------------

def test_wilson_known_values():
    z2 = stats.Z95 ** 2
    assert stats.wilson_interval(0, 10) == (0.0, pytest.approx(z2 / (10 + z2)))  # closed form at k = 0
    assert stats.wilson_interval(10, 10) == (pytest.approx(10 / (10 + z2)), 1.0)
    lo, hi = stats.wilson_interval(5, 10)
    assert (lo, hi) == (pytest.approx(0.2366, abs=1e-4), pytest.approx(0.7634, abs=1e-4))
    assert stats.wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError, match="successes"):
        stats.wilson_interval(3, 2)


def test_wilson_contains_rate_and_narrows_with_trials():
    for n in (1, 7, 50, 500):
        for k in range(0, n + 1, max(1, n // 7)):
            lo, hi = stats.wilson_interval(k, n)
            assert 0.0 <= lo <= k / n <= hi <= 1.0
    assert np.diff(stats.wilson_interval(42, 50)) > np.diff(stats.wilson_interval(420, 500))


def test_clopper_pearson_closed_forms_and_scipy():
    # k = 0: upper = 1 - (alpha/2)^(1/n); k = n: lower = (alpha/2)^(1/n)
    assert stats.clopper_pearson(0, 10)[1] == pytest.approx(1 - 0.025 ** 0.1, abs=1e-9)
    assert stats.clopper_pearson(10, 10)[0] == pytest.approx(0.025 ** 0.1, abs=1e-9)
    beta = pytest.importorskip("scipy.stats").beta
    for k, n in ((1, 10), (5, 10), (37, 50), (3, 500)):
        lo, hi = stats.clopper_pearson(k, n)
        assert lo == pytest.approx(beta.ppf(0.025, k, n - k + 1), abs=1e-9)
        assert hi == pytest.approx(beta.ppf(0.975, k + 1, n - k), abs=1e-9)


# --- rotations ---------------------------------------------------------------------------------------------------

def _rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _rodrigues(v):
    angle = np.linalg.norm(v)
    if angle == 0:
        return np.eye(3)
    k = v / angle
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * kx @ kx


def test_euler_to_axis_angle_matches_static_xyz_matrices():
    rng = np.random.default_rng(0)
    for rpy in [*rng.uniform(-math.pi, math.pi, (200, 3)), *rng.uniform(-0.05, 0.05, (50, 3))]:
        v = rotations.euler_to_axis_angle(rpy)
        expected = _rz(rpy[2]) @ _ry(rpy[1]) @ _rx(rpy[0])  # transforms3d 'sxyz'
        np.testing.assert_allclose(_rodrigues(v), expected, atol=1e-9)
        assert 0.0 <= np.linalg.norm(v) < 2 * math.pi


def test_euler_to_axis_angle_single_axes_and_identity():
    np.testing.assert_allclose(rotations.euler_to_axis_angle([0.3, 0, 0]), [0.3, 0, 0], atol=1e-12)
    np.testing.assert_allclose(rotations.euler_to_axis_angle([0, -0.2, 0]), [0, -0.2, 0], atol=1e-12)
    np.testing.assert_allclose(rotations.euler_to_axis_angle([0, 0, 0.1]), [0, 0, 0.1], atol=1e-12)
    np.testing.assert_array_equal(rotations.euler_to_axis_angle([0, 0, 0]), [0, 0, 0])


def test_euler_to_axis_angle_matches_scipy_for_small_deltas():
    rotation = pytest.importorskip("scipy.spatial.transform").Rotation
    rpy = np.random.default_rng(1).uniform(-0.3, 0.3, (100, 3))
    ours = np.stack([rotations.euler_to_axis_angle(r) for r in rpy])
    np.testing.assert_allclose(ours, rotation.from_euler("xyz", rpy).as_rotvec(), atol=1e-10)


# --- action maps -------------------------------------------------------------------------------------------------

def test_libero_gripper_and_passthrough():
    # policy gripper: absolute 1 = open (bin centres 0.0 / 0.996); LIBERO: -1 = open, +1 = close
    a = np.array([0.1, -0.2, 0.3, 0.01, -0.02, 0.03, 0.996], np.float32)
    out = libero.libero_action(a)
    assert out.dtype == np.float64 and out.shape == (7,)
    np.testing.assert_array_equal(out[:6], a[:6].astype(np.float64))
    assert out[6] == -1.0
    assert libero.libero_action(np.r_[np.zeros(6), 0.0])[6] == 1.0
    assert libero.libero_action(np.r_[np.zeros(6), 0.3])[6] == 1.0
    assert libero.libero_action(np.r_[np.zeros(6), 0.7])[6] == -1.0
    assert a[6] == np.float32(0.996)  # the input is not modified


def test_simpler_action_layout_and_gripper():
    a = np.array([0.01, -0.02, 0.005, 0.0, 0.0, 0.2, 0.996])
    out = simpler.simpler_action(a)
    np.testing.assert_allclose(out, [0.01, -0.02, 0.005, 0.0, 0.0, 0.2, 1.0], atol=1e-12)
    assert simpler.simpler_action(np.r_[np.zeros(6), 0.0])[6] == -1.0  # close
    assert simpler.widowx_gripper(0.5) == -1.0 and simpler.widowx_gripper(0.51) == 1.0


def test_task_tables_match_the_protocol():
    assert [s.max_steps for s in libero.SUITES.values()] == [220, 280, 300, 520, 400]
    assert libero.DUMMY_ACTION == (0, 0, 0, 0, 0, 0, -1)
    assert {t: (v.max_steps, v.instruction) for t, v in simpler.TASKS.items()} == {
        "widowx_spoon_on_towel": (60, "put the spoon on the towel"),
        "widowx_carrot_on_plate": (60, "put carrot on plate"),
        "widowx_stack_cube": (60, "stack the green block on the yellow block"),
        "widowx_put_eggplant_in_basket": (120, "put eggplant into yellow basket")}
    assert libero.LiberoConfig().deviations() == [] and simpler.SimplerConfig().deviations() == []
    assert libero.LiberoConfig(max_steps=5).steps_for("libero_10") == 5
    assert libero.LiberoConfig().steps_for("libero_10") == 520
    with pytest.raises(EvalError, match="50 initial states"):
        libero.LiberoConfig(trials=51)
    with pytest.raises(EvalError, match="unknown"):
        libero.LiberoConfig(suites=("libero_nope",))
    with pytest.raises(EvalError, match="unknown"):
        simpler.SimplerConfig(tasks=("widowx_fly",))


def test_unnorm_key_checks():
    assert libero.check_unnorm_key("libero_goal", {"unnorm_key": "libero_goal_no_noops"}, "s") == \
        "libero_goal_no_noops"
    with pytest.raises(EvalError, match="libero_goal_no_noops"):
        libero.check_unnorm_key("libero_goal", {"unnorm_key": "libero_spatial_no_noops"}, "s")
    assert simpler.check_unnorm_key({"unnorm_key": "bridge_orig"}, "s") == "bridge_orig"
    with pytest.raises(EvalError, match="bridge_orig"):
        simpler.check_unnorm_key({"unnorm_key": "libero_10_no_noops"}, "s")


# --- images ------------------------------------------------------------------------------------------------------

def test_rotate180_and_policy_images():
    img = np.arange(4 * 6 * 3, dtype=np.uint8).reshape(4, 6, 3)
    r = rotate180(img)
    assert r.flags.c_contiguous and r[0, 0].tolist() == img[-1, -1].tolist()
    np.testing.assert_array_equal(rotate180(r), img)
    frame = np.random.default_rng(0).integers(0, 256, (256, 256, 3), dtype=np.uint8)
    frame[:128] = 255  # bright top half in camera coordinates
    sent = libero.policy_image(frame, jpeg=False)
    assert sent[200:].mean() > 250 and sent[:100].mean() < 200  # now at the bottom: upright view
    lossy = libero.policy_image(frame)
    assert lossy.shape == (256, 256, 3) and lossy.dtype == np.uint8 and not np.array_equal(lossy, sent)
    assert np.abs(lossy.astype(int) - sent.astype(int)).mean() < 40  # a JPEG round trip, not another image
    small = simpler.policy_image(np.zeros((480, 640, 3), np.uint8))
    assert small.shape == (128, 128, 3)
    with pytest.raises(EvalError, match="uint8"):
        libero.policy_image(np.zeros((8, 8, 3), np.float32))


def test_jpeg_and_resize_helpers():
    flat = np.full((32, 32, 3), 77, np.uint8)
    assert np.abs(jpeg_roundtrip(flat).astype(int) - 77).max() <= 1
    assert resize_square(flat, 8).shape == (8, 8, 3)


# --- policy adapter ----------------------------------------------------------------------------------------------

def test_parse_address_and_reply_checks():
    assert parse_address("127.0.0.1:8000") == ("127.0.0.1", 8000)
    assert parse_address(":9") == ("127.0.0.1", 9)
    for bad in ("localhost", "h:0", "h:x", "h:70000"):
        with pytest.raises(EvalError, match="HOST:PORT"):
            parse_address(bad)
    np.testing.assert_array_equal(_check_action(np.ones((1, 7)), "s"), np.ones(7, np.float32))
    with pytest.raises(ServerError, match="shape"):
        _check_action(np.ones((2, 7)), "s")
    with pytest.raises(ServerError, match="non-finite"):
        _check_action(np.r_[np.zeros(6), np.nan], "s")


def test_local_policy_adapter():
    class Result:
        action = np.arange(7, dtype=np.float64)
        motion = "move forward"
        timing = {"infer_ms": 1.0}

    class Fake:
        metadata = {"unnorm_key": "libero_spatial_no_noops"}

        def infer(self, image, instruction, *, motion=None):
            assert image.shape == (4, 4, 3) and instruction == "go" and motion is None
            return Result()

    reply = LocalPolicy(Fake()).infer(np.zeros((4, 4, 3), np.uint8), "go")
    assert reply.action.dtype == np.float32 and reply.motion == "move forward" and reply.timing["infer_ms"] == 1.0


# --- results -----------------------------------------------------------------------------------------------------

def _records():
    R = results.EpisodeRecord
    return [R("libero_spatial", "a", 0, True, 10), R("libero_spatial", "a", 1, False, 220),
            R("libero_spatial", "b", 0, True, 30), R("libero_goal", "c", 0, False, 300)]


def test_summary_rates_and_paper_table():
    s = results.summarize(_records(), ["libero_spatial", "libero_object", "libero_goal"],
                          {"libero_spatial": ["a", "b"], "libero_goal": ["c"]}, benchmark="libero")
    assert s["columns"]["libero_spatial"]["tasks"]["a"] | {"ci95": None} == \
        {"success": 0.5, "ci95": None, "episodes": 2, "successes": 1}
    assert s["columns"]["libero_spatial"]["success"] == pytest.approx(2 / 3)
    assert "libero_object" not in s["columns"]
    assert s["average"] == pytest.approx((2 / 3 + 0.0) / 2) and s["episodes"] == 4
    other = results.summarize(_records()[:1], ["libero_spatial"], {"libero_spatial": ["a"]}, benchmark="libero")
    table = results.paper_table([("w/ motion", s), ("w/o motion", other)], libero.table_columns([s]), baseline=1)
    lines = table.splitlines()
    assert lines[0] == "| Model | LIBERO-Spatial | LIBERO-Object | LIBERO-Goal | LIBERO-Long | Average | Δ Avg. |"
    assert lines[2].startswith("| w/ motion | 66.7 [") and lines[2].endswith("| 33.3 | -66.7 |")
    assert lines[3].endswith("| 100.0 | – |")
    assert "| 2/3 |" in results.task_table(s, "libero_spatial")
    with pytest.raises(EvalError, match="baseline"):
        results.paper_table([("x", s)], libero.table_columns([s]), baseline=3)


def test_episode_log_resumes_and_refuses_other_settings(tmp_path):
    log = results.EpisodeLog(tmp_path, {"benchmark": "libero", "config": {"trials": 2}})
    for r in _records()[:2]:
        log.append(r)
    with open(log.path, "a") as f:
        f.write('{"column": "libero_spatial", "ta')  # a kill in the middle of a line
    again = results.EpisodeLog(tmp_path, {"benchmark": "libero", "config": {"trials": 2}})
    assert set(again.done) == {("libero_spatial", "a", 0), ("libero_spatial", "a", 1)}
    again.append(_records()[2])
    assert len(results.EpisodeLog(tmp_path, {"benchmark": "libero", "config": {"trials": 2}}).done) == 3
    with pytest.raises(EvalError, match="trials"):
        results.EpisodeLog(tmp_path, {"benchmark": "libero", "config": {"trials": 3}})
    (tmp_path / "bad.json").write_text(json.dumps({"x": 1}))
    with pytest.raises(EvalError, match="not a `motionvla eval` results file"):
        results.read_results(str(tmp_path / "bad.json"))


# --- light imports -----------------------------------------------------------------------------------------------

def test_clients_import_without_jax_or_simulators():
    code = ("import sys, motionvla_client.libero, motionvla_client.simpler, motionvla_client.adapter, "
            "motionvla_client.video, motionvla_jax.eval.cli\n"
            "heavy = ('jax', 'jaxlib', 'flax', 'torch', 'transformers', 'tensorflow', 'grain', 'orbax', 'libero', "
            "'robosuite', 'mujoco', 'simpler_env', 'openpi_client')\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in heavy))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout


def test_gif_rollout_video(tmp_path):
    from PIL import Image

    from motionvla_client.video import caption, write_gif

    frames = [caption(np.full((32, 48, 3), 40 * i, np.uint8), f"step {i}") for i in range(3)]
    assert frames[0].shape == (32 + 14, 48, 3) and frames[0][32:].min() == 0 and frames[1][34:].max() > 200  # caption text on black
    write_gif(str(tmp_path / "v" / "ep.gif"), frames, fps=20)
    with Image.open(tmp_path / "v" / "ep.gif") as gif:
        assert gif.n_frames == 3 and gif.size == (48, 46) and gif.info["duration"] == 50


def test_eval_table_command(tmp_path, capsys):
    from motionvla_jax.cli import main

    R = results.EpisodeRecord
    order = {"libero_spatial": ["a"], "libero_goal": ["c"]}
    for name, wins in (("with", 3), ("without", 1)):
        recs = [R("libero_spatial", "a", k, k < wins, 5) for k in range(4)] + [R("libero_goal", "c", 0, True, 5)]
        results.write_json(str(tmp_path / f"{name}.json"), results.summarize(
            recs, libero.PAPER_SUITES, order, benchmark="libero", extra={"label": name}))
    out = tmp_path / "table.md"
    assert main(["eval", "table", str(tmp_path / "with.json"), str(tmp_path / "without.json"),
                 "--baseline", "1", "--out", str(out), "--plot", str(tmp_path / "table.png")]) == 0
    rows = out.read_text().splitlines()
    assert rows[2].startswith("| with | 75.0 [") and rows[2].endswith("| 87.5 | +25.0 |")
    assert rows[3].startswith("| without | 25.0 [") and rows[3].endswith("| 62.5 | – |")
    assert capsys.readouterr().out.strip() == out.read_text().strip() + f"\nplot: {tmp_path / 'table.png'}"
    from PIL import Image

    with Image.open(tmp_path / "table.png") as png:
        assert png.size[0] > 300 and png.size[1] > 200
    from motionvla_client.plots import plot_run

    summary = results.read_results(str(tmp_path / "with.json"))
    plot_run(summary, str(tmp_path / "run.png"))
    with Image.open(tmp_path / "run.png") as png:
        assert png.size[1] > 150
    (tmp_path / "simpler.json").write_text(json.dumps({"benchmark": "simpler", "columns": {}}))
    assert main(["eval", "table", str(tmp_path / "with.json"), str(tmp_path / "simpler.json")]) == 2
    assert "different benchmarks" in capsys.readouterr().err
    assert main(["eval", "libero", "--server", "nohost", "--out", str(tmp_path / "x")]) == 2
    assert "HOST:PORT" in capsys.readouterr().err
