"""Regenerate the built-in sample of real robot motion: Meta-World scripted-expert rollouts.

    pip install -e ".[sample]"
    MUJOCO_GL=egl python scripts/make_metaworld_sample.py --out motionvla_jax/assets/metaworld_sample.npz

Nobody here wrote these trajectories: they are what Meta-World's own scripted experts (metaworld 3.1.1, physics
only, no rendering) do on their tasks. The script only converts them to the package's standardized 7-D action
convention so the motion labeler sees them exactly as it sees a standardized OXE dataset:

* Frames. Meta-World actions and hand positions are in the world frame, where the Sawyer arm reaches along +y and
  its left is -x. The standard convention is +x forward, +y left, +z up, so (x, y, z)_std = (y, -x, z)_world.
* Scale. The expert's xyz command is clipped to [-1, 1] (the environment clips it too) and multiplied by the
  environment's action scale (1 cm per unit), giving metres per step; Meta-World has no rotation action (zeros).
* Gripper. Meta-World's last action is a finger effort where +1 closes; the standard is an absolute command with
  1 = open, 0 = closed, so gripper = 1 - clip(effort, 0, 1) (OpenVLA's invert(clip(g, 0, 1)) convention).
* State. The hand position (obs[0:3], same frame change), zeros for roll/pitch/yaw, and the finger opening obs[3].

Episodes stop at the first successful step, as a demonstration would. Control rate: 80 Hz (dt = 0.0125 s).
The environment, initial states and conventions are the sim room's (motionvla_jax/sim/metaworld_env.py); the
10 Hz RLDS dataset for training is `motionvla sim generate metaworld`.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

from motionvla_jax.sim import metaworld_env as mw

# The sample's tasks (instructions come from the sim room's one table, motionvla_jax/sim/metaworld_env.py).
SAMPLE_TASKS = ("pick-place-v3", "reach-v3", "push-v3", "drawer-open-v3", "drawer-close-v3",
                "button-press-topdown-v3", "door-open-v3", "window-open-v3", "peg-insert-side-v3", "basketball-v3",
                "coffee-push-v3", "hammer-v3")
FPS = mw.SIM_HZ


def rollout(env: mw.MetaWorldEnv, init: mw.InitialState) -> tuple[np.ndarray, np.ndarray, bool]:
    """One expert episode at the full 80 Hz physics rate, in the standardized 7-D convention (see the docstring)."""
    obs = env.reset(init)
    policy = mw.expert_policy(env.task)
    actions, states, success = [], [], False
    while not env.done:
        command = mw.clip_command(policy.get_action(obs))
        state = np.zeros(7, np.float32)
        state[:3] = mw.to_standard_xyz(obs[:3])
        state[6] = obs[3]
        action = np.zeros(7, np.float32)
        action[:3] = mw.to_standard_xyz(command[:3]) * mw.ACTION_SCALE_M
        action[6] = mw.gripper_open(command[3])
        actions.append(action)
        states.append(state)
        obs, _, success = env.step(command)
        if success:
            break
    return np.stack(actions), np.stack(states), success


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="motionvla_jax/assets/metaworld_sample.npz")
    parser.add_argument("--episodes-per-task", type=int, default=2)
    args = parser.parse_args(argv)

    os.environ.setdefault("MUJOCO_GL", "egl")
    actions, states, ends, tasks, instructions = [], [], [], [], []
    jobs = [init for task in SAMPLE_TASKS for init in mw.initial_states(task, 0, args.episodes_per_task)]
    start = time.time()
    for i, init in enumerate(jobs):
        with mw.MetaWorldEnv(init.task, image_size=None) as env:
            a, s, ok = rollout(env, init)
        if not ok:
            print(f"skip {init.label}: the expert did not succeed in {mw.MAX_SIM_STEPS} steps", file=sys.stderr)
            continue
        actions.append(a)
        states.append(s)
        ends.append(sum(len(x) for x in actions))
        tasks.append(init.task)
        instructions.append(mw.TASKS[init.task])
        eta = (time.time() - start) / (i + 1) * (len(jobs) - i - 1)
        print(f"[{i + 1}/{len(jobs)}] {init.label}: {len(a)} steps (ETA {eta:.0f} s)", file=sys.stderr)
    np.savez_compressed(
        args.out,
        actions=np.concatenate(actions),
        states=np.concatenate(states),
        episode_ends=np.asarray(ends, np.int64),
        fps=np.float64(FPS),
        tasks=np.asarray(tasks),
        instructions=np.asarray(instructions),
        source=np.asarray("metaworld==3.1.1 scripted experts, mujoco==3.3.0; scripts/make_metaworld_sample.py"),
    )
    print(f"wrote {args.out}: {len(ends)} episodes, {ends[-1]} steps", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
