"""Generate the physical motion-label benchmark: simulated arms driven by operator models, annotated from the
realized path by the benchmark's own annotator (annotate.py). Deterministic: the same command writes the same file.

* Teleop sources (robosuite 1.4.1, Panda, OSC_POSE, 20 Hz; physics only): phone, spacemouse, keyboard, contact
  (operators.py). Contact runs with OSC position limits, which act as end stops, and presses on the table.
* Meta-World v3 scripted experts (mujoco mocap, 80 Hz) subsampled to 10 Hz: every 8th state; the 10 Hz action is
  the sum of the 8 clipped xyz commands, the gripper the command at the kept step.

Seeds: split "tune" (the labeler's defaults are chosen on it) and split "test" (held back, reported). No recorded
demonstrations of any package are read.

    MUJOCO_GL=egl .venv/bin/python benchmarks/motion_physical/generate.py [--out FILE.npz]
    (default: benchmarks/motion_physical/trajectories.npz)
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from annotate import annotate  # noqa: E402
from operators import OPERATORS  # noqa: E402

TELEOP_SOURCES = ("phone", "spacemouse", "keyboard", "contact")
SPLITS = {"tune": (0, 1, 2, 3, 4, 5), "test": (100, 101, 102, 103, 104, 105)}
TELEOP_SECONDS = 18.0
METAWORLD_TASKS = ("reach-v3", "push-v3", "pick-place-v3", "door-open-v3", "drawer-close-v3", "button-press-v3",
                   "window-open-v3", "peg-insert-side-v3", "coffee-push-v3", "assembly-v3")
METAWORLD_SEEDS = {"tune": (0, 1), "test": (100, 101)}
METAWORLD_SUBSAMPLE = 8  # 80 Hz -> 10 Hz
CONTACT_LIMITS = [[-0.28, -0.2, 0.70], [0.08, 0.2, 1.15]]  # metres, world frame: the end stops of "contact"


def _robosuite_env(source: str):
    import robosuite as suite
    from robosuite import load_controller_config

    cfg = load_controller_config(default_controller="OSC_POSE")
    if source == "contact":
        cfg["position_limits"] = CONTACT_LIMITS
    return suite.make("Lift", robots="Panda", controller_configs=cfg, has_renderer=False,
                      has_offscreen_renderer=False, use_camera_obs=False, control_freq=20, horizon=100000,
                      ignore_done=True, reward_shaping=False)


def teleop_episode(env, source: str, seed: int) -> dict:
    np.random.seed(seed)  # robosuite's reset draws its initial joint noise from numpy's global generator
    obs = env.reset()
    rng = np.random.default_rng([TELEOP_SOURCES.index(source), seed])
    op = OPERATORS[source](rng, obs["robot0_eef_pos"].copy())
    steps = int(TELEOP_SECONDS * op.fps)
    pos, quat, act = [], [], []
    for _ in range(steps):
        pos.append(obs["robot0_eef_pos"].copy())
        quat.append(obs["robot0_eef_quat"].copy())
        a = op.act(pos[-1])
        act.append(a)
        obs, _, _, _ = env.step(a)
    act = np.array(act)
    actions = np.concatenate([act[:, :6], (1.0 - act[:, 6:7]) / 2.0], axis=1)  # gripper 1 = open
    return {"actions": actions, "eef_pos": np.array(pos), "eef_quat": np.array(quat), "fps": op.fps}


def metaworld_episode(task: str, seed: int) -> dict:
    import gymnasium
    import metaworld  # noqa: F401  (registers the environments)
    from metaworld.policies import ENV_POLICY_MAP

    env = gymnasium.make("Meta-World/MT1", env_name=task, seed=seed)
    obs, _ = env.reset(seed=seed)
    policy = ENV_POLICY_MAP[task]()
    pos, cmd, grip = [], [], []
    acc = np.zeros(3)
    success_at = None
    for t in range(env.unwrapped.max_path_length):
        a = np.clip(policy.get_action(obs), -1, 1)
        if t % METAWORLD_SUBSAMPLE == 0:
            if t:
                cmd.append(acc)
            acc = np.zeros(3)
            pos.append(obs[:3].copy())
            grip.append(1.0 - float(np.clip(a[3], 0, 1)))  # +1 = close -> 1 = open
        acc = acc + a[:3]
        obs, _, _, _, info = env.step(a)
        if info.get("success") and success_at is None:
            success_at = t
        if success_at is not None and t >= success_at + 12 * METAWORLD_SUBSAMPLE:  # 1.2 s after success
            break
    cmd.append(acc)
    env.close()
    n = len(pos)
    actions = np.zeros((n, 7))
    actions[:, :3] = np.array(cmd)[:n]
    actions[:, 6] = grip
    return {"actions": actions, "eef_pos": np.array(pos), "eef_quat": None, "fps": 10.0}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(HERE / "trajectories.npz"))
    parser.add_argument("--quick", action="store_true", help="one episode per source and split (a smoke run)")
    args = parser.parse_args(argv)
    from tqdm import tqdm

    jobs = []
    for split, seeds in SPLITS.items():
        for source in TELEOP_SOURCES:
            for seed in seeds[:1] if args.quick else seeds:
                jobs.append(("teleop", source, split, seed))
    for split, seeds in METAWORLD_SEEDS.items():
        for task in METAWORLD_TASKS[:2] if args.quick else METAWORLD_TASKS:
            for seed in seeds[:1] if args.quick else seeds:
                jobs.append(("metaworld", task, split, seed))
    envs = {}
    episodes = []
    start = time.perf_counter()
    for kind, name, split, seed in tqdm(jobs, desc="episodes"):
        if kind == "teleop":
            if name not in envs:
                envs[name] = _robosuite_env(name)
            ep = teleop_episode(envs[name], name, seed)
            source = name
        else:
            ep = metaworld_episode(name, seed)
            source = "metaworld"
        ep["truth"] = annotate(ep["eef_pos"], ep["eef_quat"], ep["actions"][:, 6], ep["fps"])
        ep.update(source=source, task=name, split=split, seed=seed)
        episodes.append(ep)
    for env in envs.values():
        env.close()

    def cat(key, width, fill=0.0, dtype=np.float32):
        return np.concatenate([np.full((len(e["actions"]), width), fill) if e[key] is None else e[key]
                               for e in episodes]).astype(dtype)

    np.savez_compressed(
        args.out, actions=cat("actions", 7), eef_pos=cat("eef_pos", 3), eef_quat=cat("eef_quat", 4, np.nan),
        truth=cat("truth", 6, dtype=np.int8), episode_ends=np.cumsum([len(e["actions"]) for e in episodes]),
        fps=np.array([e["fps"] for e in episodes]), source=np.array([e["source"] for e in episodes]),
        task=np.array([e["task"] for e in episodes]), split=np.array([e["split"] for e in episodes]),
        seed=np.array([e["seed"] for e in episodes]))
    size = Path(args.out).stat().st_size
    print(f"wrote {args.out}: {len(episodes)} episodes, {sum(len(e['actions']) for e in episodes)} steps, "
          f"{size / 1e6:.2f} MB, {time.perf_counter() - start:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
