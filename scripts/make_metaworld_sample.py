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
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

TASKS = {
    "pick-place-v3": "pick up the puck and place it at the goal",
    "reach-v3": "reach to the goal position",
    "push-v3": "push the puck to the goal",
    "drawer-open-v3": "open the drawer",
    "drawer-close-v3": "close the drawer",
    "button-press-topdown-v3": "press the button from the top",
    "door-open-v3": "open the door",
    "window-open-v3": "slide the window open",
    "peg-insert-side-v3": "insert the peg into the hole from the side",
    "basketball-v3": "put the ball into the basket",
    "coffee-push-v3": "push the mug under the coffee machine",
    "hammer-v3": "hammer the nail into the wall",
}
FPS = 80.0
ACTION_SCALE_M = 0.01
MAX_STEPS = 500


def _to_standard_xyz(world: np.ndarray) -> np.ndarray:
    return np.stack([world[..., 1], -world[..., 0], world[..., 2]], axis=-1)


def rollout(task: str, seed: int) -> tuple[np.ndarray, np.ndarray, bool]:
    import gymnasium as gym
    import metaworld  # noqa: F401  (registers the gymnasium ids)
    from metaworld.policies import ENV_POLICY_MAP

    env = gym.make("Meta-World/MT1", env_name=task, seed=seed)
    try:
        obs, _ = env.reset(seed=seed)
        policy = ENV_POLICY_MAP[task]()
        actions, states, success = [], [], False
        for _ in range(MAX_STEPS):
            command = np.clip(policy.get_action(obs), -1.0, 1.0)
            state = np.zeros(7, np.float32)
            state[:3] = _to_standard_xyz(obs[:3])
            state[6] = obs[3]
            action = np.zeros(7, np.float32)
            action[:3] = _to_standard_xyz(command[:3]) * ACTION_SCALE_M
            action[6] = 1.0 - np.clip(command[3], 0.0, 1.0)
            actions.append(action)
            states.append(state)
            obs, _, _, _, info = env.step(command)
            if info["success"]:
                success = True
                break
        return np.stack(actions), np.stack(states), success
    finally:
        env.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="motionvla_jax/assets/metaworld_sample.npz")
    parser.add_argument("--episodes-per-task", type=int, default=2)
    args = parser.parse_args(argv)

    actions, states, ends, tasks, instructions = [], [], [], [], []
    jobs = [(task, seed) for task in TASKS for seed in range(args.episodes_per_task)]
    start = time.time()
    for i, (task, seed) in enumerate(jobs):
        a, s, ok = rollout(task, seed)
        if not ok:
            print(f"skip {task} seed {seed}: the expert did not succeed in {MAX_STEPS} steps", file=sys.stderr)
            continue
        actions.append(a)
        states.append(s)
        ends.append(sum(len(x) for x in actions))
        tasks.append(task)
        instructions.append(TASKS[task])
        eta = (time.time() - start) / (i + 1) * (len(jobs) - i - 1)
        print(f"[{i + 1}/{len(jobs)}] {task} seed {seed}: {len(a)} steps (ETA {eta:.0f} s)", file=sys.stderr)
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
