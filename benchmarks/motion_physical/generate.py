"""Generate the physical motion-label benchmark: simulated arms driven by operator models, annotated from the
realized path by the benchmark's own annotator (annotate.py). Deterministic: the same command writes the same file.

* Teleop sources (robosuite 1.4.1, Panda, OSC_POSE, 20 Hz; physics only): phone, spacemouse, keyboard, contact
  (operators.py). Contact runs with OSC position limits, which act as end stops, and presses on the table.
* Human-like teleop (`human`: Lift, one Panda; `bimanual`: TwoArmLift, two Pandas side by side, each arm one
  episode of the dataset), 20 Hz: strokes, hesitations, overshoot and return, corrections, pauses of varied length,
  drift while holding, small wrist rotations with every stroke (operators.HumanOperator, BimanualOperator).
* Meta-World v3 scripted experts (mujoco mocap, 80 Hz) subsampled to 10 Hz: every 8th state; the 10 Hz action is
  the sum of the 8 clipped xyz commands, the gripper the command at the kept step.

Seeds: split "tune" (the labeler's defaults are chosen on it) and split "test" (held back, reported). No recorded
demonstrations of any package are read.

    MUJOCO_GL=egl .venv/bin/python benchmarks/motion_physical/generate.py [--out FILE.npz]
    (default: benchmarks/motion_physical/trajectories.npz)
    ... generate.py --sources human,bimanual --merge      (only these sources; the file's other episodes kept)
    ... generate.py --reannotate                          (no physics: the truth of every stored path again)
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

TELEOP_SOURCES = ("phone", "spacemouse", "keyboard", "contact", "human")
BIMANUAL_SEEDS = {"tune": (0, 1, 2, 3), "test": (100, 101, 102, 103)}  # two episodes (arms) each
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


def bimanual_env():
    import robosuite as suite
    from robosuite import load_controller_config

    cfg = load_controller_config(default_controller="OSC_POSE")
    return suite.make("TwoArmLift", robots=["Panda", "Panda"], env_configuration="single-arm-parallel",
                      controller_configs=cfg, has_renderer=False, has_offscreen_renderer=False, use_camera_obs=False,
                      control_freq=20, horizon=100000, ignore_done=True, reward_shaping=False)


def bimanual_episodes(env, seed: int) -> list[dict]:
    """One two-arm run; each arm's path and commands are one episode."""
    from operators import BimanualOperator

    np.random.seed(seed)
    obs = env.reset()
    rng = np.random.default_rng([len(TELEOP_SOURCES), seed])
    keys = ("robot0", "robot1")
    op = BimanualOperator(rng, [obs[f"{k}_eef_pos"].copy() for k in keys])
    pos, quat, act = ([[] for _ in keys] for _ in range(3))
    for _ in range(int(TELEOP_SECONDS * op.fps)):
        for i, k in enumerate(keys):
            pos[i].append(obs[f"{k}_eef_pos"].copy())
            quat[i].append(obs[f"{k}_eef_quat"].copy())
        a = op.act([p[-1] for p in pos])
        for i in range(2):
            act[i].append(a[7 * i:7 * i + 7])
        obs, _, _, _ = env.step(a)
    out = []
    for i in range(2):
        a = np.array(act[i])
        actions = np.concatenate([a[:, :6], (1.0 - a[:, 6:7]) / 2.0], axis=1)
        out.append({"actions": actions, "eef_pos": np.array(pos[i]), "eef_quat": np.array(quat[i]),
                    "fps": op.fps, "arm": i})
    return out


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


ALL_SOURCES = TELEOP_SOURCES + ("bimanual", "metaworld")


def stored_episodes(path: Path, keep) -> list[dict]:
    """The episodes of a benchmark file whose source passes `keep` (their truth is recomputed by the caller)."""
    d = np.load(path)
    ends = d["episode_ends"]
    out = []
    for i, (s, e) in enumerate(zip(np.concatenate([[0], ends[:-1]]), ends)):
        if not keep(str(d["source"][i])):
            continue
        quat = d["eef_quat"][s:e].astype(np.float64)
        out.append({"actions": d["actions"][s:e].astype(np.float64), "eef_pos": d["eef_pos"][s:e].astype(np.float64),
                    "eef_quat": None if np.isnan(quat).any() else quat, "fps": float(d["fps"][i]),
                    "source": str(d["source"][i]), "task": str(d["task"][i]), "split": str(d["split"][i]),
                    "seed": int(d["seed"][i])})
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(HERE / "trajectories.npz"))
    parser.add_argument("--quick", action="store_true", help="one episode per source and split (a smoke run)")
    parser.add_argument("--sources", default=",".join(ALL_SOURCES),
                        help=f"comma-separated sources to simulate (of {', '.join(ALL_SOURCES)})")
    parser.add_argument("--merge", action="store_true",
                        help="keep the --out file's episodes of the other sources (re-annotated)")
    parser.add_argument("--reannotate", action="store_true",
                        help="simulate nothing: re-annotate every episode of the --out file with annotate.py")
    args = parser.parse_args(argv)
    from tqdm import tqdm

    wanted = set(args.sources.split(","))
    unknown = wanted - set(ALL_SOURCES)
    if unknown:
        parser.error(f"unknown sources {sorted(unknown)} (choose from {', '.join(ALL_SOURCES)})")
    if args.reannotate:
        wanted = set()
    jobs = []
    for split, seeds in SPLITS.items():
        for source in TELEOP_SOURCES:
            for seed in seeds[:1] if args.quick else seeds:
                if source in wanted:
                    jobs.append(("teleop", source, split, seed))
    for split, seeds in BIMANUAL_SEEDS.items():
        for seed in seeds[:1] if args.quick else seeds:
            if "bimanual" in wanted:
                jobs.append(("bimanual", "bimanual", split, seed))
    for split, seeds in METAWORLD_SEEDS.items():
        for task in METAWORLD_TASKS[:2] if args.quick else METAWORLD_TASKS:
            for seed in seeds[:1] if args.quick else seeds:
                if "metaworld" in wanted:
                    jobs.append(("metaworld", task, split, seed))
    episodes = stored_episodes(Path(args.out), keep=lambda source: source not in wanted) \
        if args.merge or args.reannotate else []
    envs = {}
    start = time.perf_counter()
    for kind, name, split, seed in tqdm(jobs, desc="episodes"):
        if kind == "teleop":
            if name not in envs:
                envs[name] = _robosuite_env(name)
            new = [dict(teleop_episode(envs[name], name, seed), task=name)]
        elif kind == "bimanual":
            if name not in envs:
                envs[name] = bimanual_env()
            new = [dict(ep, task=f"bimanual-arm{ep.pop('arm')}") for ep in bimanual_episodes(envs[name], seed)]
        else:
            new = [dict(metaworld_episode(name, seed), task=name)]
        for ep in new:
            ep.update(source=name if kind != "metaworld" else "metaworld", split=split, seed=seed)
            episodes.append(ep)
    for env in envs.values():
        env.close()
    order = {s: i for i, s in enumerate(ALL_SOURCES)}
    episodes.sort(key=lambda e: (list(SPLITS).index(e["split"]), order[e["source"]], e["task"], e["seed"]))
    for ep in tqdm(episodes, desc="annotating"):
        ep["truth"] = annotate(ep["eef_pos"], ep["eef_quat"], ep["actions"][:, 6], ep["fps"])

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
