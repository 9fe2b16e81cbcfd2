"""The Meta-World experiment end to end at CI size: data for 2 tasks, a few steps of each stage for every arm, one
closed-loop episode per arm, the table, results.json and every plot written. The numbers mean nothing here; the
path (real simulator -> RLDS -> labels -> train() -> Policy -> closed loop -> report) is what is checked."""

import json
import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported
pytest.importorskip("metaworld")

from motionvla_jax.experiment import metaworld as exp  # noqa: E402


def test_config_validation_names_the_setting():
    with pytest.raises(exp.ExperimentError, match="action_only"):
        exp.preset("ci").replace(arms=("motion_pretrain",))
    with pytest.raises(exp.ExperimentError, match="server_arm"):
        exp.preset("ci").replace(server_arm="raw_motion")
    with pytest.raises(exp.ExperimentError, match="stage2_steps"):
        exp.preset("ci").replace(stage2_steps=0)
    with pytest.raises(exp.ExperimentError, match="unknown experiment mode"):
        exp.preset("huge")
    # every arm gets the same stage-2 budget; motion_pretrain starts from stage 1
    config = exp.preset("full")
    plan = exp.stage_plan(config, exp.Layout(__import__("pathlib").Path("/x")))
    stage2 = {name: cfg for name, cfg, _ in plan if name in config.arms}
    assert {cfg.steps for cfg in stage2.values()} == {config.stage2_steps}
    assert stage2["motion_pretrain"].init.checkpoint.endswith("stage1_adaptive")
    assert stage2["raw_motion"].init.checkpoint.endswith("stage1_fixed")
    assert stage2["from_scratch"].init.kind == stage2["action_only"].init.kind == "random"
    assert stage2["action_only"].data.stage == "action_only"
    assert [cfg.data.motion_method for name, cfg, _ in plan if name == "stage1_fixed"] == ["fixed"]


def test_command_line_overrides_reach_the_config(capsys):
    from motionvla_jax.cli import build_parser, main
    from motionvla_jax.experiment.cli import config_from_args

    argv = ["experiment", "metaworld", "--full", "--out", "/x", "--target-episodes", "20", "--max-steps", "63",
            "--eval-episodes", "5", "--arms", "action_only,from_scratch", "--state", "--target-tasks",
            "drawer-close-v3, handle-press-v3"]
    config = config_from_args(build_parser("experiment").parse_args(argv))
    assert (config.target_episodes, config.eval_max_steps, config.eval_episodes) == (20, 63, 5)
    assert config.arms == ("action_only", "from_scratch") and config.state
    assert config.target_tasks == ("drawer-close-v3", "handle-press-v3")
    assert config.server_arm == "action_only"  # the full mode's server arm is still one of the arms
    assert config.source_episodes == exp.preset("full").source_episodes  # what was not named stays the preset's
    # a bad value is one line naming the setting, before any data or training
    assert main(["experiment", "metaworld", "--ci", "--out", "/nonexistent/x", "--max-steps", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "eval_max_steps must be >= 1" in err[0]
    assert main(["experiment", "metaworld", "--ci", "--out", "/nonexistent/x", "--target-tasks", "drawer-shut"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "drawer-shut" in err[0]


@pytest.mark.slow
def test_ci_experiment_writes_table_results_and_plots(tmp_path):
    import importlib.util

    has_client = importlib.util.find_spec("openpi_client") is not None  # CI installs it: the websocket arm too
    config = exp.preset("ci").replace(server_arm="action_only" if has_client else None)
    results = exp.run(config, tmp_path, progress=False, compile_cache=str(tmp_path / "jax_cache"), log=lambda _: None)
    on_disk = json.loads((tmp_path / "results.json").read_text())
    assert on_disk["arms"].keys() == {"motion_pretrain", "from_scratch", "action_only"} == results["arms"].keys()
    task = config.target_tasks[0]
    for arm, r in on_disk["arms"].items():
        cell = r["tasks"][task]
        assert cell["episodes"] == 1 and cell["success"] in (0.0, 1.0)
        assert 0 <= cell["ci95"][0] <= cell["success"] <= cell["ci95"][1] <= 1
        assert r["average"] == cell["success"] and r["train"]["steps"] == config.stage2_steps
    assert on_disk["arms"]["action_only"]["evaluated_via"] == ("server" if has_client else "in-process")
    assert on_disk["arms"]["from_scratch"]["evaluated_via"] == "in-process"
    assert on_disk["arms"]["action_only"]["motion"]["heldout"] is None  # generates no motion
    held = on_disk["arms"]["motion_pretrain"]["motion"]["heldout"]
    assert held["steps"] > 0 and 0 <= held["exact"] <= held["per_axis"] <= 1
    assert on_disk["stage1"]["stage1_adaptive"]["steps"] == config.stage1_steps
    table = (tmp_path / "table.md").read_text()
    assert "Δ Avg." in table and task in table and "w/o motion" in table
    for name in ("success.png", "curves.png", f"strips/{task}.png", f"rollouts/{task}.gif"):
        assert (tmp_path / name).stat().st_size > 1000, name


def test_state_variant_feeds_the_hand_state_in_closed_loop(tmp_path):
    """``--state``: every arm's model takes the proprio token and the closed loop hands it the hand state (a policy
    that needs a state and does not get one refuses the call, so finishing the episode shows it arrived)."""
    from pathlib import Path

    from flax import nnx
    from test_policy import STATS, random_module

    from motionvla_jax.models.vla import VLA
    from motionvla_jax.policy import Policy
    from motionvla_jax.sim import evaluate as ev
    from motionvla_jax.sim import metaworld_env as mw

    config = exp.preset("ci").replace(state=True)
    cfg = exp.train_config(config, stage="finetune", data_dir=tmp_path, steps=2, name="s")
    assert cfg.model.state_dim == mw.STATE_DIM and cfg.data.state
    assert cfg.model.dino.image_size == cfg.data.image_size == config.model_image_size
    stats = {exp.DATASET: {"action": STATS["libero_spatial_no_noops"]["action"],
                           "state": {"q01": [-1.0] * 8, "q99": [1.0] * 8, "min": [-2.0] * 8, "max": [2.0] * 8}}}
    policy = Policy(random_module(lambda: VLA(cfg.model, nnx.Rngs(0))), cfg.data, stats)
    task = config.target_tasks[0]
    with mw.MetaWorldEnv(task, image_size=32) as env:
        episode = ev.run_episode(env, mw.initial_states(task, mw.EVAL_SEED, 1)[0], policy, max_steps=2,
                                 keep_frames=False)
    assert episode.steps == 2 and episode.actions.shape == (2, 7)
    # a finished run of another model (here: without the state token) is not silently reused
    run = Path(tmp_path) / "run"
    run.mkdir()
    plain = exp.train_config(exp.preset("ci"), stage="finetune", data_dir=tmp_path, steps=2, name="s")
    (run / "config.json").write_text(json.dumps(plain.to_dict()))
    with pytest.raises(exp.ExperimentError, match="another model"):
        exp._train(cfg, run)


def test_a_run_recorded_before_a_model_field_existed_is_the_same_model(tmp_path):
    model = exp.train_config(exp.preset("ci"), stage="finetune", data_dir=tmp_path, steps=2, name="s").model
    recorded = json.loads(json.dumps(model.to_dict()))
    older = {k: v for k, v in recorded.items() if k not in ("wrist_camera", "state_dim")}  # their defaults
    assert exp._same_model(recorded, model) and exp._same_model(older, model)
    assert not exp._same_model(older, model.replace(state_dim=8))
    assert not exp._same_model(dict(recorded, dino=dict(recorded["dino"], image_size=56)), model)
    assert not exp._same_model(dict(recorded, unknown_field=1), model) and not exp._same_model(None, model)


def test_a_preempted_stage_stops_the_experiment(tmp_path, monkeypatch):
    """SIGTERM ends train() early with its checkpoint saved; the experiment must stop there, not train the next arm
    from (or evaluate) a half-finished run."""
    from motionvla_jax.train import loop

    cfg = exp.train_config(exp.preset("ci"), stage="finetune", data_dir=tmp_path, steps=2, name="s")
    monkeypatch.setattr(loop, "train", lambda config, workdir: loop.TrainResult(workdir, 1, "", preempted=True))
    with pytest.raises(exp.ExperimentError, match="SIGTERM at step 1 of 2.*rerun the same command"):
        exp._train(cfg, tmp_path / "run")
