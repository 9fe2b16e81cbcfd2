"""Stage-1 sources that disagree the way OXE datasets do (sim/robots.py): each simulated robot's dataset is a real
RLDS dataset with its own declaration and statistics, and its actions, standardized through that declaration and
turned back with the robot's units and rate, are the commands the simulator was given."""

import json
import os
import warnings

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported
pytest.importorskip("metaworld")

from motionvla_jax.sim import generate as gen  # noqa: E402
from motionvla_jax.sim import metaworld_env as mw  # noqa: E402
from motionvla_jax.sim import robots  # noqa: E402

TASK = "button-press-v3"


def _expert_commands(init, substeps: int, steps: int) -> np.ndarray:
    """The clipped commands the scripted expert gave, per physics step, meaned over each dataset step's window."""
    windows = []
    with mw.MetaWorldEnv(TASK, image_size=None) as env:
        obs = env.reset(init)
        policy = mw.expert_policy(TASK)
        window = []
        while len(windows) < steps:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                command = mw.clip_command(policy.get_action(obs))
            window.append(command)
            obs, _, ok = env.step(command)
            if len(window) == substeps or ok or env.done:
                xyz = np.stack(window)[:, :3].sum(0) / substeps  # the window's displacement per nominal sub-step
                closed = (np.stack(window)[:, 3] > 0).mean() >= 0.5  # the majority state; ties closed
                windows.append(np.r_[xyz, 1.0 if closed else -1.0])
                window = []
                if ok:
                    break
    return np.stack(windows)


@pytest.fixture(scope="module")
def robot_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("robots")
    for robot in robots.DISCREPANT:
        gen.generate(gen.GenerateConfig(tasks=(TASK,), episodes=1, out=str(out), image_size=16, robot=robot),
                     progress=False)
    return out


def test_robots_differ_in_rate_units_axes_and_gripper():
    rs = robots.DISCREPANT
    assert {r.control_hz for r in rs} == {5.0, 10.0, 20.0} and {r.unit for r in rs} == set(robots.UNITS)
    assert len({r.axes for r in rs}) == 3 and {r.gripper for r in rs} == set(robots.GRIPPERS)
    assert robots.assign(("a", "b", "c", "d")) == {rs[0].name: ("a", "d"), rs[1].name: ("b",), rs[2].name: ("c",)}
    with pytest.raises(mw.SimError, match="control_hz"):
        robots.RobotConvention("x", control_hz=7.0)


def test_a_sources_actions_destandardized_with_its_declaration_are_the_simulators_commands(robot_data):
    from motionvla_jax.data import registry
    from motionvla_jax.data.sources import open_dataset

    q99 = {}
    for robot in robots.DISCREPANT:
        declaration = json.loads((robot_data / robot.name / "motionvla_dataset.json").read_text())
        assert declaration == robot.declaration()
        spec = registry.get(robot.name, str(robot_data))  # found as a user's own dataset, through its declaration
        assert spec.declaration and spec.fps == robot.control_hz
        episode = open_dataset(robot.name, str(robot_data))[0]
        init = mw.initial_states(TASK, 0, 1)[0]
        expected = _expert_commands(init, robot.substeps, len(episode.actions))
        assert len(expected) == len(episode.actions) > 1
        command = robot.command(episode.actions)
        np.testing.assert_allclose(command[:, :3], expected[:, :3], atol=1e-4, err_msg=robot.name)
        np.testing.assert_array_equal(command[:, 3], expected[:, 3], err_msg=robot.name)
        # the standardized path is in the standard frame whatever the stored axes: the same hand path for every robot
        np.testing.assert_allclose(episode.states[0, :3], mw.to_standard_xyz(_hand_start(init)), atol=1e-5)
        q99[robot.name] = np.abs(np.asarray(episode.actions[:, :3])).max()
    # units are kept (each dataset is normalized by its own statistics): cm, normalized velocity and metres differ
    slow, fast, metres = (q99[r.name] for r in robots.DISCREPANT)
    assert slow > 1.0 and 0.1 < fast <= 1.0 and metres < 0.2


def _hand_start(init) -> np.ndarray:
    with mw.MetaWorldEnv(TASK, image_size=None) as env:
        return env.reset(init)[:3]
