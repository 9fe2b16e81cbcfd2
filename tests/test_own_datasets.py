"""A user's own RLDS dataset, declared in DATA_DIR/NAME/motionvla_dataset.json: standardization against a per-step
scipy reference, one line per mismatch (file and key), stats/CLI on it unchanged, the narrow-range warning."""

import io
import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from motionvla_jax.cli import main
from motionvla_jax.data import declared, fixtures, registry, sources, stats
from motionvla_jax.data.errors import UnknownDatasetError
from motionvla_jax.data.schemas import _external, _img, _vec
from motionvla_jax.data.steps import StepTable

NAME = "my_arm"
SCHEMA = _external(8, {"image": _img(32, 32), "state": _vec(8)}, embedding=False)
DECLARATION = {
    "name": NAME, "format": "rlds", "versions": ["1.0.0"], "fps": 10,
    "image_key": "observation/image", "instruction_key": "language_instruction",
    # dxyz, delta quaternion (x, y, z, w), gripper in [-1, 1] with +1 = closed
    "action": {"key": "action", "encoding": "delta", "rotation": "quaternion", "position_at": 0, "rotation_at": 3,
               "gripper_at": 7, "gripper": {"range": [-1, 1], "open": "low"}},
    "state": {"key": "observation/state", "rotation": "quaternion", "position_at": 0, "rotation_at": 3},
}


def _episode(rng, n, e):
    euler = rng.uniform(-0.3, 0.3, (n, 3))
    euler[:, 2] = 0.0  # yaw constant: the narrow-range warning must name dimension 5
    dq = Rotation.from_euler("xyz", euler).as_quat()  # scalar-last
    action = np.concatenate([rng.normal(0, 0.01, (n, 3)), dq, rng.choice([-1.0, 1.0], (n, 1))], 1)
    state = np.concatenate([rng.normal(0, 0.1, (n, 3)), Rotation.random(n, random_state=e).as_quat(),
                            np.zeros((n, 1))], 1)
    steps = [{"action": action[t].astype(np.float32), "discount": np.float32(1), "reward": np.float32(0),
              "is_first": t == 0, "is_last": t == n - 1, "is_terminal": t == n - 1,
              "language_instruction": f"push the block {e}",
              "observation": {"image": fixtures._jpeg(np.full((32, 32, 3), 10 * t, np.uint8)),
                              "state": state[t].astype(np.float32)}} for t in range(n)]
    return {"steps": steps, "episode_metadata": {"file_path": f"ep{e}"}}, action, state


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("own")
    rng = np.random.default_rng(0)
    made = [_episode(rng, 6 + e, e) for e in range(3)]
    fixtures.write_episodes(NAME, "1.0.0", {"train": [m[0] for m in made]}, root, schema=SCHEMA)
    (root / NAME / declared.DECLARATION_FILE).write_text(json.dumps(DECLARATION))
    return root, [(m[1], m[2]) for m in made]


def test_declared_rlds_dataset_standardizes_like_a_per_step_reference(data_dir):
    root, truth = data_dir
    spec = registry.get(NAME, root)
    assert spec.fps == 10 and spec.source_format == "rlds" and spec.motion_signal == "actions"  # states: opt in
    source = sources.open_dataset(NAME, root)
    assert len(source) == 3
    for (action, state), episode in zip(truth, (source[i] for i in range(3))):
        for t in range(len(action)):
            euler = Rotation.from_quat(action[t, 3:7]).as_euler("xyz")
            gripper = 1.0 - (action[t, 7] + 1) / 2  # [-1, 1], +1 closed -> 1 open / 0 closed
            np.testing.assert_allclose(episode.actions[t], [*action[t, :3], *euler, gripper], atol=1e-5)
            np.testing.assert_allclose(episode.states[t, :3], state[t, :3], atol=1e-6)
            r = Rotation.from_euler("xyz", episode.states[t, 3:6]).as_quat()
            assert abs(abs(np.dot(r, state[t, 3:7])) - 1) < 1e-5  # same rotation (q ~ -q)
        assert episode.instruction.startswith("push the block")


def test_unknown_name_says_where_a_declaration_would_be(tmp_path):
    with pytest.raises(UnknownDatasetError, match="motionvla_dataset.json"):
        registry.get("not_declared", tmp_path)


def test_each_mismatch_against_features_is_one_line_naming_file_and_key(data_dir, tmp_path):
    root, _ = data_dir
    bad = {**DECLARATION, "image_key": "observation/wrist", "instruction_key": "observation/state",
           "state": {**DECLARATION["state"], "rotation_at": 6}}  # needs 10 values, features.json says 8
    work = tmp_path / NAME
    work.mkdir()
    (work / "1.0.0").symlink_to(root / NAME / "1.0.0", target_is_directory=True)
    (work / declared.DECLARATION_FILE).write_text(json.dumps(bad))
    with pytest.raises(declared.DeclarationError) as info:
        sources.open_dataset(NAME, tmp_path)
    lines = info.value.problems
    assert len(lines) == 3, lines
    assert all(line.startswith(f"{work / '1.0.0' / 'features.json'}: ") for line in lines), lines
    assert any("observation/wrist: declared as the image" in line and "no such feature" in line for line in lines)
    assert any("observation/state: declared as the instruction" in line for line in lines)
    assert any("observation/state: the state layout needs a vector of at least 10" in line for line in lines)


def test_malformed_declaration_lists_every_problem_with_file_and_key(tmp_path):
    path = tmp_path / "x.json"
    bad = {"name": "x", "fps": 0, "image_key": "i", "colour": 1,
           "action": {"key": "a", "rotation": "rodrigues", "encoding": "absolute",
                      "gripper": {"range": [1, -1], "open": "top"}}}
    path.write_text(json.dumps(bad))
    with pytest.raises(declared.DeclarationError) as info:
        declared.load(path)
    text = str(info.value)
    for key in ("colour: unknown key", "fps:", "action.rotation:", "action.gripper.open:", "action.gripper.range:",
                "action.encoding: 'absolute' targets need a 'state'"):
        assert f"{path}: {key}" in text, (key, text)
    assert len(info.value.problems) == 6


def _steps(rows):
    return StepTable({"steps": rows}, dataset="t", episode=0)


def test_absolute_targets_become_deltas_from_the_state():
    rng = np.random.default_rng(1)
    n = 5
    state_euler = rng.uniform(-0.5, 0.5, (n, 3))
    delta = Rotation.from_euler("xyz", rng.uniform(-0.2, 0.2, (n, 3)))
    target = delta * Rotation.from_euler("xyz", state_euler)  # base-frame composition
    pos, move = rng.normal(0, 1, (n, 3)), rng.normal(0, 0.05, (n, 3))
    rows = [{"a": np.r_[pos[t] + move[t], target[t].as_rotvec(), 0.02 * (t % 2)].astype(np.float32),
             "s": np.r_[pos[t], state_euler[t]].astype(np.float32)} for t in range(n)]
    spec = declared.parse({"name": "abs", "fps": 5, "image_key": "i", "action": {
        "key": "a", "encoding": "absolute", "rotation": "axis_angle", "gripper_at": 6,
        "gripper": {"range": [0, 0.02], "open": "high", "binarize": True}}, "state": {"key": "s"}}, "abs.json")
    out = spec.standardize_fn(_steps(rows))
    np.testing.assert_allclose(out.actions[:, :3], move, atol=1e-5)
    np.testing.assert_allclose(out.actions[:, 3:6], delta.as_euler("xyz"), atol=1e-5)
    np.testing.assert_array_equal(out.actions[:, 6], [0, 1, 0, 1, 0])


def test_relative_gripper_goes_through_rel2abs():
    rows = [{"a": np.r_[np.zeros(6), g].astype(np.float32)} for g in (0, 1, 0, -1, 0)]  # +1 = open here
    spec = declared.parse({"name": "rel", "fps": 5, "image_key": "i", "action": {
        "key": "a", "gripper": {"relative": True, "open": "high"}}}, "rel.json")
    np.testing.assert_array_equal(spec.standardize_fn(_steps(rows)).actions[:, 6], [0, 1, 1, 0, 0])
    assert spec.motion_signal == "actions"  # no state declared


def test_stats_cli_on_a_declared_dataset_warns_about_the_narrow_dimension(data_dir, tmp_path, capsys):
    root, truth = data_dir
    out = tmp_path / "dataset_statistics.json"
    assert main(["data", "stats", NAME, "--data-dir", str(root), "--out", str(out), "--no-cache"]) == 0
    err = capsys.readouterr().err
    assert f"stats {NAME}: warning: action dimension 5 (dyaw) has q01 ~= q99" in err
    assert "dimension 3" not in err and "dimension 4" not in err
    entry = stats.load_dataset_statistics(out)[NAME]
    assert entry["num_trajectories"] == 3 and entry["num_transitions"] == sum(len(a) for a, _ in truth)
    actions = np.concatenate([sources.open_dataset(NAME, root, "all")[i].actions for i in range(3)])
    np.testing.assert_allclose(entry["action"]["q99"], np.quantile(actions.astype(np.float64), 0.99, 0), atol=1e-7)
    assert stats.narrow_dimensions(entry) == [line.split("warning: ", 1)[1] for line in err.splitlines()
                                              if "warning: action dimension" in line]


def test_declaration_found_through_the_env_var_when_it_cannot_sit_beside_the_data(data_dir, tmp_path, monkeypatch):
    root, _ = data_dir
    readonly = tmp_path / "data"
    (readonly / NAME).mkdir(parents=True)
    (readonly / NAME / "1.0.0").symlink_to(root / NAME / "1.0.0", target_is_directory=True)
    with pytest.raises(UnknownDatasetError):
        registry.get(NAME, readonly)
    specs = tmp_path / "specs"
    specs.mkdir()
    (specs / f"{NAME}.json").write_text(json.dumps(DECLARATION))
    monkeypatch.setenv(declared.SEARCH_ENV, str(specs))
    assert registry.get(NAME, readonly).declaration == str(specs / f"{NAME}.json")
    assert len(sources.open_dataset(NAME, readonly)) == 3


def test_state_takes_no_action_keys_and_the_action_needs_a_gripper_index():
    with pytest.raises(declared.DeclarationError) as info:
        declared.parse({"name": "x", "fps": 5, "image_key": "i", "action": {"key": "a", "gripper_at": None},
                        "state": {"key": "s", "gripper": {"open": "low"}}}, "x.json")
    assert info.value.problems == [
        "x.json: action.gripper_at: must be a non-negative integer index, got None",
        "x.json: state.gripper: unknown key (known: axes, key, position_at, rotation, rotation_at)"]


def test_the_path_labeler_is_opted_into_and_needs_a_state():
    with pytest.raises(declared.DeclarationError, match="motion_signal: 'states' needs a 'state'"):
        declared.parse({"name": "p", "fps": 5, "image_key": "i", "motion_signal": "states",
                        "action": {"key": "a"}}, "p.json")
