"""Meta-World data generation and closed-loop evaluation on the real simulator (metaworld 3.1.1, mujoco 3.3.0, EGL).

The 10 Hz convention is checked by replay: the recorded 7-D actions, applied over their 8 physics steps each from
the same initial state, must solve the task again. The dataset is checked through tfds and the project's own reader.
"""

import json
import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported: it picks its GL backend at import
pytest.importorskip("metaworld")

from motionvla_jax.sim import evaluate as ev  # noqa: E402
from motionvla_jax.sim import generate as gen  # noqa: E402
from motionvla_jax.sim import metaworld_env as mw  # noqa: E402

TASKS = ("drawer-close-v3", "button-press-topdown-v3")


def test_action_mapping_round_trips_and_clips():
    rng = np.random.default_rng(0)
    commands = rng.uniform(-2, 2, (8, 4))
    commands[:, 3] = [1, 1, 1, 1, 1, 0, 0, 0]  # five closing sub-steps out of eight
    action = mw.standard_action(commands)
    clipped = np.clip(commands, -1, 1)
    world = clipped[:, :3].sum(0) * mw.ACTION_SCALE_M
    np.testing.assert_allclose(action[:3], [world[1], -world[0], world[2]], rtol=1e-6)  # (y, -x, z)
    assert action[3:6].tolist() == [0, 0, 0] and action[6] == 0.0  # mostly closed -> 0 (1 = open)
    command = mw.command_from_action(action)
    np.testing.assert_allclose(command[:3] * mw.SUBSTEPS, clipped[:, :3].sum(0), rtol=1e-6, atol=1e-9)
    assert command[3] == 1.0  # closed -> effort +1
    assert mw.command_from_action(np.array([1, 0, 0, 0, 0, 0, 1.0]))[1] == 1.0  # clipped, world +y
    with pytest.raises(mw.SimError, match="7 finite"):
        mw.command_from_action(np.array([np.nan] * 7))
    with pytest.raises(mw.SimError, match="unknown Meta-World task"):
        mw.check_tasks(["reach-v2"])


def brown(pixels):
    x = pixels.astype(int)
    return ((x[..., 0] > x[..., 1]) & (x[..., 1] > x[..., 2]) & (x[..., 0] - x[..., 2] > 25)).mean()


class Replay:
    """Plays back recorded actions, whatever the image says (the open-loop check of the 10 Hz convention)."""

    def __init__(self, actions):
        self.actions, self.t = actions, 0

    def infer(self, image, instruction):
        assert image.dtype == np.uint8 and image.shape == (48, 48, 3) and instruction == mw.TASKS[TASKS[0]]
        action = self.actions[min(self.t, len(self.actions) - 1)]
        self.t += 1
        return type("Result", (), {"action": action, "motion": ""})()


class Still:
    def infer(self, image, instruction):
        return type("Result", (), {"action": np.array([0, 0, 0, 0, 0, 0, 1.0]), "motion": "stop"})()


def test_expert_is_deterministic_frames_upright_and_replay_at_10hz_succeeds():
    task = TASKS[0]
    init = mw.initial_states(task, 0, 2)
    with mw.MetaWorldEnv(task, image_size=48) as env:
        policy = mw.expert_policy(task)
        first = gen.expert_episode(env, init[0], policy)
        gen.expert_episode(env, init[1], policy)  # another episode in between must not change the next
        again = gen.expert_episode(env, init[0], mw.expert_policy(task))
        assert first.success and 3 <= len(first) <= 20
        np.testing.assert_array_equal(first.actions, again.actions)
        np.testing.assert_array_equal(first.images, again.images)
        assert first.images.shape == (len(first), 48, 48, 3)
        # xyz of one step is at most 8 sub-steps x 1 cm; no rotation; the expert closes nothing to close a drawer
        assert np.abs(first.actions[:, :3]).max() <= 0.08 + 1e-6 and not first.actions[:, 3:6].any()
        # Upright: the brown table is at the bottom, none of it at the top, for the free camera and for a named
        # camera (which Meta-World renders upside down and render() flips).
        with mw.MetaWorldEnv(task, image_size=48, camera=mw.CameraConfig(name="corner")) as named:
            named.reset(init[0])
            corner = named.render()
        for frame in (first.images[0], corner):
            assert brown(frame[:6]) < 0.05 and brown(frame[-6:]) > 0.15
        replayed = ev.run_episode(env, init[0], Replay(first.actions), max_steps=ev.DEFAULT_MAX_STEPS,
                                  keep_frames=True)
        assert replayed.success and replayed.steps <= len(first) + 1 and len(replayed.frames) == replayed.steps
        still = ev.run_episode(env, init[0], Still(), max_steps=5, keep_frames=False)
        assert not still.success and still.steps == 5 and still.frames is None


def test_generate_writes_a_real_rlds_dataset_resumably(tmp_path, capsys):
    import tensorflow_datasets as tfds

    from motionvla_jax.data import sources
    from motionvla_jax.data.pipeline import build_pipeline
    from motionvla_jax.data.pipeline_config import PipelineConfig

    config = gen.GenerateConfig(tasks=TASKS, episodes=2, out=str(tmp_path), image_size=32)
    result = gen.generate(config, progress=False)
    assert result.episodes == {t: 2 for t in TASKS} and result.path == tmp_path / "metaworld_v3" / "1.0.0"
    cached = sorted((tmp_path / ".metaworld_episodes").glob("*.npz"))
    assert len(cached) == 4 + sum(result.failures.values())
    # Resumable: a second run reuses everything; with the dataset gone it is rebuilt from the cache, identically.
    assert gen.generate(config, progress=False) == result
    first_bytes = (result.path / "features.json").read_text()
    import shutil

    shutil.rmtree(result.path)
    for path in cached:
        os.utime(path, (0, 0))
    assert gen.generate(config, progress=False).steps == result.steps
    assert all(os.stat(p).st_mtime == 0 for p in cached)  # nothing re-simulated
    assert (result.path / "features.json").read_text() == first_bytes
    with pytest.raises(mw.SimError, match="already exists"):
        gen.generate(gen.GenerateConfig(tasks=TASKS[:1], episodes=1, out=str(tmp_path), image_size=32))

    builder = tfds.builder_from_directory(str(result.path))
    info = json.loads((result.path / "dataset_info.json").read_text())
    assert info["fileFormat"] == "array_record" and "10 Hz" in info["description"]
    assert builder.info.splits["train"].num_examples == 4
    step_features = builder.info.features["steps"]
    assert step_features["observation"]["image"].shape == (32, 32, 3)
    assert step_features["action"].shape == (7,)

    episodes = sources.open_dataset("metaworld_v3", str(tmp_path))
    raw = sources.EpisodeSource(result.path, "train")
    seen = set()
    for i in range(len(episodes)):
        episode, record = episodes[i], raw[i]
        meta = record["episode_metadata"]
        task = meta["task"].decode()
        seen.add(task)
        assert episode.fps == 10 and episode.instruction == mw.TASKS[task]
        assert float(meta["control_hz"]) == 10 and float(meta["sim_hz"]) == 80 and meta["success_substep"] > 0
        steps = [record["steps"][t] for t in range(len(episode))]
        assert steps[0]["is_first"] and steps[-1]["is_last"] and steps[-1]["is_terminal"]
        assert not any(s["is_last"] or s["is_first"] for s in steps[1:-1]) and steps[-1]["reward"] == 1.0
        np.testing.assert_array_equal(np.stack([s["action"] for s in steps]), episode.actions)
        assert np.all(episode.states[:, 3:6] == 0) and episode.states.shape == episode.actions.shape
        np.testing.assert_allclose(episode.states[:, 6], episode.actions[:, 6])
    assert seen == set(TASKS)

    pipe = build_pipeline(PipelineConfig(datasets=("metaworld_v3",), data_dir=str(tmp_path), stage="finetune",
                                         batch_size=4, seq_len=112, image_size=28, augment=False))
    batch = next(iter(pipe))
    assert batch.images.shape == (4, 28, 28, 3) and batch.motion_codes.shape == (4, 6)
    assert not batch.motion_codes[:, 3:5].any()  # no tilt/rotate in Meta-World


def test_evaluator_yields_named_values_and_motion_agreement():
    config = ev.EvalConfig(tasks=TASKS[:1], episodes=2, image_size=48, max_steps=3, keep_frames=1)
    reference = ev.MotionReference(fps=10, q01=np.full(7, -0.05), q99=np.full(7, 0.05))
    evaluator = ev.MetaWorldEvaluator(config, motion_reference=reference, progress=False)
    values = dict(evaluator.run(Still()))
    assert values[f"{TASKS[0]}/success"] == 0.0 and values["average/success"] == 0.0
    assert values[f"{TASKS[0]}/ci95_hi"] > 0.5  # Wilson interval of 0/2
    assert values["motion/agreement_exact"] == 1.0  # said "stop", stood still
    episodes = evaluator.last.tasks[TASKS[0]].episodes
    assert episodes[0].frames is not None and episodes[1].frames is None
    assert episodes[0].label != episodes[1].label
    assert evaluator.last.table()["tasks"][TASKS[0]]["episodes"] == 2


def test_cli_bad_task_is_one_line(tmp_path, capsys):
    from motionvla_jax.cli import main

    assert main(["sim", "generate", "metaworld", "--tasks", "reach-v3,nope-v3", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nope-v3" in err[0] and err[0].startswith("motionvla sim generate: error:")
