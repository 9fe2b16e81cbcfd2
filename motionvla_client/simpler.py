"""SimplerEnv Bridge (WidowX) closed-loop evaluation: the paper's Table 2 tasks (REFERENCE_ALGORITHMS.md §5.3).

SimplerEnv renders with SAPIEN, which needs a Vulkan GPU (SIMULATORS_AND_DATA.md §4): this module imports without
it, its conversions are unit-tested here, and ``evaluate`` runs where ``simpler_env`` is installed (docs/eval.md).
The protocol:
- the 4 WidowX tasks of ``simpler_env`` with their instructions and step limits (gym ``max_episode_steps``: 60, 60,
  60, 120), built by ``simpler_env.make(task)`` (prepackaged visual-matching config: control at 5 Hz, the real-image
  overlay on ``3rd_view_camera``); the episode runs to the step limit and succeeds if its last step is terminated
  (SimplerEnv's ``run_maniskill2_eval_single_episode`` scores ``done`` at the final step);
- 24 object configurations per task, ``reset(options={"obj_init_options": {"episode_id": k}})`` for k = 0..23, as
  SimplerEnv's official Bridge script (``--obj-episode-range 0 24``);
- the image from ``get_image_from_maniskill2_obs_dict``, one JPEG round trip and a Lanczos resize to 128 px (MiniVLA's
  client, imitating Bridge's low-resolution source); the policy resizes it to its own size;
- the action: xyz as is, roll/pitch/yaw -> axis-angle (transforms3d ``euler2axangle`` convention), gripper
  ``+1 if g > 0.5 else -1`` (Bridge is already 1 = open, so no inversion; SimplerEnv's own OpenVLA adapter).
Results as in ``libero.py``: episodes.jsonl (resumable), results.json, results.md in the paper's Table 2 layout.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from motionvla_client import results as R
from motionvla_client.adapter import PolicyLike
from motionvla_client.errors import EvalError
from motionvla_client.images import check_image, jpeg_roundtrip, resize_square
from motionvla_client.rotations import euler_to_axis_angle


@dataclasses.dataclass(frozen=True)
class SimplerTask:
    name: str  # simpler_env task name
    gym_id: str
    max_steps: int  # the gym registration's max_episode_steps
    instruction: str  # env.get_language_instruction() of the task (recorded; the env's own text is sent)
    header: str  # column header of the paper's Table 2


TASKS: dict[str, SimplerTask] = {t.name: t for t in (
    SimplerTask("widowx_spoon_on_towel", "PutSpoonOnTableClothInScene-v0", 60, "put the spoon on the towel",
                "Spoon/Towel"),
    SimplerTask("widowx_carrot_on_plate", "PutCarrotOnPlateInScene-v0", 60, "put carrot on plate", "Carrot/Plate"),
    SimplerTask("widowx_stack_cube", "StackGreenCubeOnYellowCubeBakedTexInScene-v0", 60,
                "stack the green block on the yellow block", "Stack Blocks"),
    SimplerTask("widowx_put_eggplant_in_basket", "PutEggplantInBasketScene-v0", 120,
                "put eggplant into yellow basket", "Eggplant/Basket"),
)}
CONTROL_HZ = 5.0
BRIDGE_UNNORM_KEYS = ("bridge_orig", "bridge_dataset", "bridge")
BRIDGE_IMAGE_SIZE = 128  # MiniVLA's client: resize to 128 first, like Bridge's low-resolution source


@dataclasses.dataclass(frozen=True)
class SimplerConfig:
    tasks: tuple[str, ...] = tuple(TASKS)
    episodes: int = 24  # object configurations 0..episodes-1 (official Bridge script: 24)
    first_episode: int = 0
    max_steps: int | None = None  # cap below the task limit (smoke runs); recorded as a deviation
    downscale: int | None = BRIDGE_IMAGE_SIZE  # None = send the frame at camera resolution
    jpeg: bool = True
    videos: bool = False
    unnorm_check: bool = True

    def __post_init__(self):
        unknown = [t for t in self.tasks if t not in TASKS]
        if unknown or not self.tasks or len(set(self.tasks)) != len(self.tasks):
            raise EvalError(f"SimplerConfig.tasks: unknown or repeated {unknown or list(self.tasks)}; choose from "
                            f"{list(TASKS)}")
        if self.episodes < 1 or self.first_episode < 0:
            raise EvalError(f"SimplerConfig: episodes={self.episodes}, first_episode={self.first_episode}")
        if self.max_steps is not None and self.max_steps < 1:
            raise EvalError(f"SimplerConfig.max_steps: must be >= 1, got {self.max_steps}")
        if self.downscale is not None and self.downscale < 8:
            raise EvalError(f"SimplerConfig.downscale: must be >= 8 px, got {self.downscale}")

    def steps_for(self, task: str) -> int:
        full = TASKS[task].max_steps
        return full if self.max_steps is None else min(full, self.max_steps)

    def deviations(self) -> list[str]:
        out = []
        if set(self.tasks) != set(TASKS):
            out.append(f"tasks {list(self.tasks)} instead of the paper's four")
        if (self.first_episode, self.episodes) != (0, 24):
            out.append(f"object episodes {self.first_episode}..{self.first_episode + self.episodes - 1} "
                       "instead of 0..23")
        if self.max_steps is not None:
            out.append(f"max steps capped at {self.max_steps}")
        if self.downscale != BRIDGE_IMAGE_SIZE or not self.jpeg:
            out.append("non-default image path")
        return out

    def to_json(self) -> dict:
        return dataclasses.asdict(self) | {"tasks": list(self.tasks)}


# ---------------------------------------------------------------------------------------------------------------
# Pure pieces (unit-tested without a simulator)


def widowx_gripper(g: float) -> float:
    """Policy gripper (absolute, 1 = open) -> WidowX command (+1 = open, -1 = close)."""
    return 1.0 if float(g) > 0.5 else -1.0


def simpler_action(action: np.ndarray) -> np.ndarray:
    """Policy action [7] (xyz, roll/pitch/yaw deltas, gripper 0..1) -> SimplerEnv's [xyz, axis-angle, gripper]."""
    a = np.asarray(action, dtype=np.float64).reshape(7)
    return np.concatenate([a[:3], euler_to_axis_angle(a[3:6]), [widowx_gripper(a[6])]])


def policy_image(frame: np.ndarray, *, jpeg: bool = True, downscale: int | None = BRIDGE_IMAGE_SIZE) -> np.ndarray:
    """The 3rd-view camera frame -> the image the policy gets (JPEG round trip, Lanczos to 128 px)."""
    image = check_image(frame, "SimplerEnv 3rd_view_camera image")
    if jpeg:
        image = jpeg_roundtrip(image)
    return resize_square(image, downscale) if downscale else image


def check_unnorm_key(metadata: Mapping[str, Any], source: str) -> str:
    key = metadata.get("unnorm_key")
    if key not in BRIDGE_UNNORM_KEYS:
        raise EvalError(f"{source}: the policy de-normalizes with unnorm_key={key!r}, but SimplerEnv Bridge needs "
                        f"one of {list(BRIDGE_UNNORM_KEYS)} (serve or load a checkpoint with --unnorm-key KEY, or pass "
                        "--no-unnorm-check)")
    return key


@dataclasses.dataclass
class EpisodeOutcome:
    success: bool
    steps: int
    motions: list[str]
    frames: list[np.ndarray]
    seconds: float
    instruction: str


def run_episode(env: Any, get_image: Callable[[Any, Any], np.ndarray], policy: PolicyLike, episode_id: int, *,
                max_steps: int, jpeg: bool = True, downscale: int | None = BRIDGE_IMAGE_SIZE,
                record: bool = False) -> EpisodeOutcome:
    """One episode: reset to object configuration ``episode_id``, act until the step limit (truncated); success is
    the last step's ``terminated``, as SimplerEnv's own evaluator scores it (a success that is undone later, e.g. an
    object that slides off the plate, does not count)."""
    start = time.monotonic()
    obs, _ = env.reset(options={"obj_init_options": {"episode_id": episode_id}})
    instruction = env.get_language_instruction()
    motions: list[str] = []
    frames: list[np.ndarray] = []
    success = truncated = False
    steps = 0
    while not truncated and steps < max_steps:
        frame = get_image(env, obs)
        reply = policy.infer(policy_image(frame, jpeg=jpeg, downscale=downscale), instruction)
        motions.append(reply.motion)
        if record:
            frames.append(np.asarray(frame))
        obs, _, success, truncated, _ = env.step(simpler_action(reply.action))
        success, truncated = bool(success), bool(truncated)
        steps += 1
    if record:
        frames.append(np.asarray(get_image(env, obs)))
    return EpisodeOutcome(success, steps, motions, frames, time.monotonic() - start, instruction)


def import_simpler():
    """``(simpler_env, get_image_from_maniskill2_obs_dict)``; one clear error where SimplerEnv is not installed."""
    try:
        import simpler_env
        from simpler_env.utils.env.observation_utils import get_image_from_maniskill2_obs_dict
    except ImportError as err:
        raise EvalError("SimplerEnv is not installed (it needs a Vulkan GPU; see docs/eval.md: git clone "
                        "simpler-env/SimplerEnv with ManiSkill2_real2sim, pip install -e both) "
                        f"({err})") from None
    return simpler_env, get_image_from_maniskill2_obs_dict


def simulator_versions() -> dict:
    return R.package_versions(("simpler_env", "mani_skill2_real2sim", "sapien", "numpy", "openpi-client"))


def evaluate(policy: PolicyLike, config: SimplerConfig, out_dir: str, *, label: str = "policy",
             progress: bool = True, policy_id: Mapping[str, Any] | None = None) -> dict:
    """Runs the configured tasks / object episodes and writes the result files; returns the results dict."""
    from tqdm.auto import tqdm

    simpler_env, get_image = import_simpler()
    if config.unnorm_check:
        check_unnorm_key(policy.metadata, getattr(policy, "address", "policy"))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    log = R.EpisodeLog(out, {"benchmark": "simpler", "config": config.to_json(), "policy": dict(policy_id or {})})
    episode_ids = range(config.first_episode, config.first_episode + config.episodes)
    total = len(config.tasks) * config.episodes
    bar = tqdm(total=total, initial=len(log.done), desc="SimplerEnv episodes", unit="ep", disable=not progress)
    successes = sum(r.success for r in log.done.values())

    def write_summary(complete: bool) -> dict:
        summary = R.summarize(log.done.values(), config.tasks, {t: [t] for t in config.tasks}, benchmark="simpler",
                              extra={"label": label, "complete": complete, "protocol": config.to_json(),
                                     "deviations": config.deviations(), "policy": dict(policy.metadata),
                                     "control_hz": CONTROL_HZ, "versions": simulator_versions()})
        R.write_outputs(out, summary, render_markdown(summary), plot=True)
        return summary

    try:
        for task in config.tasks:
            if all((task, task, k) in log.done for k in episode_ids):
                continue
            env = simpler_env.make(task)
            try:
                for k in episode_ids:
                    if (task, task, k) in log.done:
                        continue
                    outcome = run_episode(env, get_image, policy, k, max_steps=config.steps_for(task),
                                          jpeg=config.jpeg, downscale=config.downscale, record=config.videos)
                    record = R.EpisodeRecord(task, task, k, outcome.success, outcome.steps,
                                             round(outcome.seconds, 3), tuple(outcome.motions), outcome.instruction)
                    log.append(record)
                    successes += record.success
                    if config.videos:
                        from motionvla_client.video import write_episode

                        tag = "success" if outcome.success else "failure"
                        write_episode(str(out / "videos" / f"{task}_episode{k:02d}_{tag}.gif"), outcome.frames,
                                      outcome.motions, fps=CONTROL_HZ)
                    bar.update(1)
                    bar.set_postfix(success=f"{successes}/{len(log.done)}", task=task)
            finally:
                env.close()
            write_summary(complete=False)
    finally:
        bar.close()
    return write_summary(complete=len(log.done) >= total)


def table_columns() -> list[tuple[str, str]]:
    return [(t.name, t.header) for t in TASKS.values()]


def render_markdown(summary: Mapping) -> str:
    label = summary.get("label", "policy")
    parts = [f"# SimplerEnv Bridge (WidowX) success rates (%), 95% Wilson intervals: {label}", "",
             R.paper_table([(label, summary)], table_columns()), ""]
    deviations = summary.get("deviations") or []
    parts.append("Protocol: 4 tasks x 24 object episodes (SimplerEnv's Bridge script)." if not deviations
                 else "Not the full protocol: " + "; ".join(deviations) + ".")
    if not summary.get("complete", True):
        parts.append("The run is not finished; rates cover the episodes done so far.")
    return "\n".join(parts) + "\n"
