"""Registry coverage and the pure gripper/rotation helpers, each against a plain reference."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from motionvla_jax.data import registry
from motionvla_jax.data import transforms as tr
from motionvla_jax.data.errors import UnknownDatasetError

PAPER_SETS = {
    "furniture_bench_dataset_converted_externally_to_rlds", "jaco_play", "taco_play", "viola",
    "berkeley_autolab_ur5", "stanford_hydra_dataset_converted_externally_to_rlds",
    "austin_sailor_dataset_converted_externally_to_rlds", "libero_spatial_no_noops", "libero_object_no_noops",
    "libero_goal_no_noops", "libero_10_no_noops", "bridge_orig",
}


SIMULATED = {"metaworld_v3"}  # self-generated (motionvla sim generate), version 1.0.0


def test_registry_covers_the_papers_datasets_with_release_versions():
    assert set(registry.names()) == PAPER_SETS | SIMULATED
    for name in PAPER_SETS:
        spec = registry.get(name)
        expected = "1.0.0" if name.startswith("libero") or name == "bridge_orig" else "0.1.0"
        assert spec.versions == (expected,)
        assert spec.fps > 0
    assert registry.get("bridge_orig").fps == 5 and registry.get("libero_10_no_noops").fps == 20
    assert registry.get("taco_play").fps == 15 and registry.get("jaco_play").image_key == "observation/image"


def test_unknown_dataset_is_a_value_error_listing_names():
    with pytest.raises(UnknownDatasetError, match="jaco_play") as info:
        registry.get("jaco")
    assert isinstance(info.value, ValueError)


def test_spec_validates():
    with pytest.raises(ValueError, match="fps"):
        registry.DatasetSpec(name="x", versions=("1",), fps=0, image_key="i", instruction_key="t",
                             standardize_fn=registry.standardize_libero)


# --- gripper helpers against per-step references written from the definitions ---------------------------------

def binarize_reference(g):
    out = []
    for t in range(len(g)):
        # the value of the first decided step at or after t; the raw last value if none (OpenVLA's scan carry)
        value = float(g[-1])
        for u in range(t, len(g)):
            if g[u] > 0.95 or g[u] < 0.05:
                value = float(g[u] > 0.95)
                break
        out.append(value)
    return np.array(out, np.float32)


def rel2abs_reference(g):
    commands = [value for value in g if abs(value) > 0.1]
    # Before the first command the gripper is in the state that command leaves: closed if it opens.
    closed = bool(commands) and commands[0] < -0.1
    out = []
    for value in g:
        if value > 0.1:
            closed = True
        elif value < -0.1:
            closed = False
        out.append(0.0 if closed else 1.0)
    return np.array(out, np.float32)


gripper_values = st.lists(st.sampled_from([0.0, 0.02, 0.5, 0.7, 0.97, 1.0]), min_size=1, max_size=20)
relative_values = st.lists(st.sampled_from([-1.0, -0.5, -0.05, 0.0, 0.05, 0.5, 1.0]), min_size=1, max_size=20)


@settings(max_examples=200, deadline=None)
@given(gripper_values)
def test_binarize_matches_reference(g):
    np.testing.assert_array_equal(tr.binarize_gripper(np.array(g)), binarize_reference(g))


@settings(max_examples=200, deadline=None)
@given(relative_values)
def test_rel2abs_matches_reference(g):
    np.testing.assert_array_equal(tr.rel2abs_gripper(np.array(g)), rel2abs_reference(g))


def test_gripper_worked_examples():
    np.testing.assert_array_equal(tr.binarize_gripper(np.array([1.0, 0.5, 0.0, 0.3, 1.0, 0.6])),
                                  np.array([1, 0, 0, 1, 1, 0.6], np.float32))
    np.testing.assert_array_equal(tr.rel2abs_gripper(np.array([0.0, 1.0, 0.0, -1.0, 0.0])), [1, 0, 0, 1, 1])
    np.testing.assert_array_equal(tr.rel2abs_gripper(np.array([0.0, -1.0, 0.0])), [0, 1, 1])
    np.testing.assert_array_equal(tr.rel2abs_gripper(np.zeros(3)), [1, 1, 1])
    np.testing.assert_array_equal(tr.invert_gripper(np.array([0.0, 1.0])), [1, 0])


# --- rotations against scipy (extrinsic xyz = lowercase "xyz"; quaternions scalar-last) ---------------------------

@pytest.fixture
def rotations():
    return Rotation.random(64, random_state=3)


def test_euler_from_quaternion_matches_scipy(rotations):
    np.testing.assert_allclose(tr.euler_from_quaternion(rotations.as_quat()), rotations.as_euler("xyz"), atol=1e-5)


def test_quaternion_from_euler_matches_scipy(rotations):
    ours = tr.quaternion_from_euler(rotations.as_euler("xyz"))
    ref = rotations.as_quat()
    np.testing.assert_allclose(np.abs((ours * ref).sum(-1)), 1.0, atol=1e-5)  # same rotation up to sign


def test_axis_angle_round_trip_and_scipy(rotations):
    rotvec = rotations.as_rotvec()
    np.testing.assert_allclose(tr.euler_from_axis_angle(rotvec), rotations.as_euler("xyz"), atol=1e-5)
    back = tr.axis_angle_from_euler(rotations.as_euler("xyz"))
    np.testing.assert_allclose(Rotation.from_rotvec(back).as_matrix(), rotations.as_matrix(), atol=1e-5)
    np.testing.assert_allclose(tr.euler_from_axis_angle(np.zeros((1, 3))), 0.0, atol=1e-7)


def test_matrix_conversions_match_scipy(rotations):
    np.testing.assert_allclose(tr.matrix_from_euler(rotations.as_euler("xyz")), rotations.as_matrix(), atol=1e-6)
    np.testing.assert_allclose(tr.euler_from_matrix(rotations.as_matrix()), rotations.as_euler("xyz"), atol=1e-5)


def test_fixture_gripper_blocks_are_at_least_two_steps():
    from motionvla_jax.data import fixtures

    rng = np.random.default_rng(0)
    for num_steps in (5, 6, 7, 12) * 25:
        open_ = fixtures.make_latent(rng, num_steps).open
        changes = np.flatnonzero(np.diff(open_)) + 1
        blocks = np.diff(np.concatenate([[0], changes, [num_steps]]))
        assert blocks.min() >= 2 and open_[0] == 1 and (open_ == 0).any()
    with pytest.raises(ValueError, match=">= 5 steps"):
        fixtures.make_latent(rng, 4)
