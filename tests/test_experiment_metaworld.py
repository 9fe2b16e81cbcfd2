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
    with pytest.raises(exp.ExperimentError, match="sources"):
        exp.preset("ci").replace(sources="mixed")
    with pytest.raises(exp.ExperimentError, match="only arms that speak motion"):
        exp.preset("ci").replace(skip_motion_eval=("action_only",))


# What each arm's stages train on: (stage-1 targets, stage-2 targets); None = no stage 1.
INTENDED = {"motion_pretrain": ({"motion"}, {"motion", "action"}), "action_pretrain": ({"action"}, {"action"}),
            "from_scratch": (None, {"motion", "action"}), "action_only": (None, {"action"}),
            "raw_motion": ({"motion"}, {"motion", "action"}), "motion_drop": ({"motion"}, {"motion", "action"})}


def _targets(data_config) -> set[str]:
    """Which parts of a training sequence are loss targets for this data config's stage (the real prompt code)."""
    import numpy as np

    from motionvla_jax.tokens import ActionTokenizer, PromptBuilder, load_qwen_tokenizer

    actions = ActionTokenizer()
    builder = PromptBuilder(load_qwen_tokenizer(data_config.tokenizer_path), data_config.prompt_config, actions)
    motion_ids = set(builder.tokenizer.encode("move up", add_special_tokens=False))
    prompt = builder.build("open the drawer", data_config.stage, motion="move up", action_ids=actions.encode(
        np.zeros(7)))
    targets = set(prompt.ids[prompt.loss_mask].tolist())
    return {part for part, present in (("motion", bool(targets & motion_ids)),
                                       ("action", bool(actions.is_action(np.asarray(sorted(targets))).any())))
            if present}


def test_every_arms_stage_masks_are_the_intended_ones():
    from pathlib import Path

    config = exp.preset("full")
    assert set(config.arms) == set(INTENDED) == set(exp.ARMS)
    layout = exp.Layout(Path("/x"), config.sources)
    plan = exp.stage_plan(config, layout)
    runs = {(name, seed): (cfg, start) for name, seed, cfg, start in plan}
    for arm, (stage1, stage2) in INTENDED.items():
        for seed in config.seeds_of(arm):
            cfg, start = runs[arm, seed]
            assert _targets(cfg.data) == stage2, arm
            assert cfg.steps == config.stage2_steps and cfg.model == runs["action_only", 0][0].model, arm
            assert cfg.data.datasets == (exp.DATASET,) and cfg.data.seed == cfg.init.seed == seed
            if stage1 is None:
                assert start is None and cfg.init.kind == "random", arm
                continue
            assert cfg.init.kind == "checkpoint" and Path(cfg.init.checkpoint) == start, arm
            first = next(c for (name, s), (c, _) in runs.items() if s == seed and layout.run(name, s) == start)
            assert _targets(first.data) == stage1 and first.steps == config.stage1_steps, arm
            # both pretrainings read the same discrepant sources, declared robots, not the targets' dataset
            assert first.data.datasets == exp.source_datasets(config) and len(first.data.datasets) == 3
    assert runs["motion_drop", 0][0].data.motion_drop_rate == config.motion_drop_rate > 0
    assert runs["motion_pretrain", 0][0].data.motion_drop_rate == 0
    assert [c.data.motion_method for (name, _), (c, _) in runs.items() if name == "stage1_fixed"] == ["fixed"]
    # 3 seeds of the two pretrainings and w/o motion, one of the others; a stage 1 shared by two arms runs once
    assert {a: len(config.seeds_of(a)) for a in config.arms} == {
        "motion_pretrain": 3, "action_pretrain": 3, "action_only": 3, "from_scratch": 1, "raw_motion": 1,
        "motion_drop": 1}
    assert len(plan) == len(set(runs)) == 7 + 12
    # --uniform: the same arms on one metaworld_v3 source dataset; only the runs that depend on stage 1 move
    uniform = config.replace(sources="uniform")
    flat = exp.Layout(Path("/x"), "uniform")
    assert exp.source_datasets(uniform) == (exp.DATASET,) and flat.source == Path("/x/data/source")
    assert flat.run("motion_pretrain", 1) == Path("/x/runs/motion_pretrain-seed1")
    assert layout.run("motion_pretrain", 1) == Path("/x/runs/discrepant/motion_pretrain-seed1")
    assert layout.run("action_only", 1) == flat.run("action_only", 1)  # shared: no stage 1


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
def test_ci_experiment_writes_table_results_and_plots_and_its_seed_loop_resumes(tmp_path, monkeypatch):
    """The whole ci mode (discrepant sources, four arms, two seeds of w/o motion), killed while training the second
    seed and rerun: the rerun trains only what was unfinished and reuses every finished seed's run and evaluation."""
    import importlib.util
    from pathlib import Path

    from motionvla_jax.train import loop

    has_client = importlib.util.find_spec("openpi_client") is not None  # CI installs it: the websocket arm too
    config = exp.preset("ci").replace(server_arm="action_only" if has_client else None)
    real_train, trained = loop.train, []

    def train(cfg, workdir, **kw):
        trained.append(Path(workdir).name)
        if trained.count("action_only-seed1") == 1 and trained[-1] == "action_only-seed1":  # killed here, once
            raise KeyboardInterrupt
        return real_train(cfg, workdir, **kw)

    monkeypatch.setattr(loop, "train", train)
    run = lambda: exp.run(config, tmp_path, progress=False, compile_cache=str(tmp_path / "jax_cache"),  # noqa: E731
                          log=lambda _: None)
    with pytest.raises(KeyboardInterrupt):
        run()
    seed0 = tmp_path / "eval" / "action_only" / "seed0" / "results.json"
    before = seed0.stat().st_mtime_ns
    # seed by seed: every arm of seed 0 (a stage 1 shared by two arms once), then seed 1
    assert trained == ["stage1_adaptive-seed0", "stage1_action-seed0", "motion_pretrain-seed0",
                       "action_pretrain-seed0", "action_only-seed0", "motion_drop-seed0", "action_only-seed1"]
    results = run()
    assert trained[7:] == ["action_only-seed1"]  # only the unfinished seed is trained again
    assert seed0.stat().st_mtime_ns == before  # a finished seed's evaluation is reused, not redone

    on_disk = json.loads((tmp_path / "results.json").read_text())
    assert on_disk["arms"].keys() == set(config.arms) == results["arms"].keys()
    assert on_disk["sources"] == "discrepant" and on_disk["arms"]["action_only"]["seeds"] == [0, 1]
    task = config.target_tasks[0]
    for arm, r in on_disk["arms"].items():
        cell = r["tasks"][task]
        assert cell["episodes"] == len(r["seeds"]) and cell["success"] in (0.0, 0.5, 1.0)
        assert 0 <= cell["ci95"][0] <= cell["success"] <= cell["ci95"][1] <= 1 and cell["spread"] >= 0
        assert r["average"] == cell["success"] and r["train"]["steps"] == config.stage2_steps
        for seed, per_seed in r["per_seed"].items():  # each arm x seed has its own results.json
            assert json.loads((tmp_path / per_seed["results"]).read_text())["seed"] == int(seed)
        assert set(r["paired"]) == {f"vs_{ref}" for ref in ("action_only", "action_pretrain") if ref != arm}
    assert on_disk["arms"]["action_only"]["evaluated_via"] == ("server" if has_client else "in-process")
    assert on_disk["arms"]["action_only"]["motion"]["heldout"] is None  # generates no motion
    held = on_disk["arms"]["motion_pretrain"]["motion"]["heldout"]
    assert held["steps"] > 0 and 0 <= held["exact"] <= held["per_axis"] <= 1
    skip = on_disk["arms"]["motion_drop"]["skip_motion"]
    assert skip["tasks"][task]["episodes"] == 1 and skip["control_hz"] > 0
    assert set(on_disk["steering"]["motion_pretrain"]) == {"move forward", "move backward", "move left",
                                                           "move right", "move up", "move down"}
    assert set(on_disk["stage1"]) == {"discrepant/stage1_adaptive-seed0", "discrepant/stage1_action-seed0"}
    assert {k for k in on_disk["data"] if k.startswith("source")} == {"source mw_robot_slow_cm",
                                                                     "source mw_robot_fast_vel"}
    table = (tmp_path / "table.md").read_text()
    assert "Δ Avg." in table and task in table and "w/o motion" in table and "Full mode" in table
    assert "vs action pretraining" in table and "move up" in table and "without motion text" in table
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
