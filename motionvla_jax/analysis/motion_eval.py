"""Generated motion against the labeler's labels on a held-out split, and the action error: the policy's own metrics.

Why from the pipeline's parts: the reference labels must come from the labeler exactly as the pipeline runs it (on the
whole episode, with the dataset's fps and the split's signal quantiles), so rows, episodes, labels and images come
from the data room's ``Pipeline`` (``loader.episode`` and ``records.load_image``), and the prediction from
``Policy`` as a client would call it (raw image + instruction). Per step: exact motion match, per-part match (x, y,
z, tilt, rotate, gripper), action L1 in the dataset's units and in normalized units, and the action L1 when the
policy is given the labeler's motion text (motion override), which shows what a correct motion is worth.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from motionvla_jax.motion.text import CODE_FIELDS, code_to_text


@dataclasses.dataclass(frozen=True)
class MotionReport:
    dataset: str
    split: str
    samples: int
    skipped: int  # sampled steps of episodes that could not be read or labelled
    exact: float | None  # motion code equal in all six parts
    per_part: dict[str, float] | None
    action_l1: float | None  # mean |a_pred - a_true| over dims and samples, dataset units
    action_l1_per_dim: list[float] | None
    action_l1_normalized: float | None  # the same in [-1, 1] units
    oracle_action_l1: float | None  # with the labeler's motion text given as override
    checkpoint: str | None = None

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _rows(pipe, max_samples: int) -> np.ndarray:
    rows = np.stack([np.asarray(pipe.rows[i]) for i in range(len(pipe.rows))]) if len(pipe.rows) else np.zeros((0, 3))
    if max_samples and len(rows) > max_samples:  # evenly spaced over the split, so long splits are covered
        rows = rows[np.linspace(0, len(rows) - 1, max_samples).round().astype(int)]
    return rows.astype(np.int64)


def held_out_pipeline(policy, data_dir: str, split: str):
    """The data room's pipeline over ``policy.unnorm_key``'s dataset: ``split``, no augmentation, in order."""
    from motionvla_jax.data.pipeline import build_pipeline

    config = dataclasses.replace(policy.data_config, datasets=(policy.unnorm_key,), data_dir=data_dir, split=split,
                                 augment=False, shuffle=False, num_epochs=1, num_workers=0)
    return build_pipeline(config, process_index=0, process_count=1)


def evaluate_motion(policy, pipe, *, max_samples: int = 256, batch_size: int = 8, progress: bool = True,
                    oracle: bool = True) -> MotionReport:
    """Runs ``policy`` on up to ``max_samples`` steps of ``pipe`` (a held-out ``Pipeline`` of one dataset)."""
    from motionvla_jax.progress import progress as progress_bar

    from motionvla_jax.data.normalize import normalize_actions
    from motionvla_jax.data.records import load_image

    from motionvla_jax.data.errors import DataError
    from motionvla_jax.motion.errors import MotionInputError

    rows = _rows(pipe, max_samples)
    skipped = 0
    if len(rows) == 0:
        raise ValueError(f"dataset {policy.unnorm_key!r}, split {pipe.loader.config.split!r}: no steps to evaluate")
    truth_codes, truth_actions, pred_codes, pred_actions, oracle_actions = [], [], [], [], []
    bar = progress_bar(len(rows), f"analyze motion {policy.unnorm_key}", unit="step", disable=not progress)
    for start in range(0, len(rows), batch_size):
        chunk = rows[start:start + batch_size]
        images, instructions, codes, actions = [], [], [], []
        wrists, states = [], []  # the optional inputs, only for a checkpoint that sees them
        kept = []
        for d, e, s in chunk:
            try:
                episode, labels = pipe.loader.episode(int(d), int(e))
            except (DataError, MotionInputError):  # a bad episode: counted, as the pipeline would skip it
                skipped += 1
                continue
            kept.append((d, e, s))
            images.append(np.asarray(load_image(episode, int(s), policy.image_size)))
            if policy.wrist_camera:
                wrists.append(np.asarray(load_image(episode, int(s), policy.image_size, wrist=True)))
            if policy.state_dim:
                states.append(episode.proprio[int(s)])
            instructions.append(episode.instruction)
            codes.append(labels[int(s)])
            actions.append(episode.actions[int(s)])
        real = len(kept)
        bar.update(len(chunk))
        if not real:
            continue
        pad = batch_size - real  # one batch shape for the whole run: no recompiles on the last chunk
        images += [images[0]] * pad
        instructions += [instructions[0]] * pad
        extra = {}
        if wrists:
            extra["wrist_images"] = wrists + [wrists[0]] * pad
        if states:
            extra["states"] = states + [states[0]] * pad
        result = policy.infer_batch(images, instructions, **extra)
        truth_codes += codes
        truth_actions += actions
        if result.motion_codes is not None:
            pred_codes.append(result.motion_codes[:real])
        if result.actions is not None:
            pred_actions.append(result.actions[:real])
            if oracle and policy.generates_motion:
                texts = [code_to_text(c) for c in codes] + [code_to_text(codes[0])] * pad
                oracle_actions.append(policy.infer_batch(images, instructions, texts, **extra).actions[:real])
    bar.close()
    if not truth_codes:
        raise ValueError(f"dataset {policy.unnorm_key!r}: all {len(rows)} sampled steps were in bad episodes")
    truth_codes = np.stack(truth_codes).astype(np.int8)
    truth_actions = np.stack(truth_actions).astype(np.float32)
    exact = per_part = l1 = l1_dim = l1_norm = oracle_l1 = None
    if pred_codes:
        pred = np.concatenate(pred_codes)
        exact = float(np.mean(np.all(pred == truth_codes, axis=1)))
        per_part = {name: float(np.mean(pred[:, k] == truth_codes[:, k])) for k, name in enumerate(CODE_FIELDS)}
    if pred_actions:
        pred = np.concatenate(pred_actions)
        err = np.abs(pred - truth_actions)
        l1, l1_dim = float(err.mean()), err.mean(axis=0).tolist()
        stats = policy.action_statistics
        l1_norm = float(np.abs(normalize_actions(pred, stats) - normalize_actions(truth_actions, stats)).mean())
        if oracle_actions:
            oracle_l1 = float(np.abs(np.concatenate(oracle_actions) - truth_actions).mean())
    return MotionReport(dataset=policy.unnorm_key, split=pipe.loader.config.split, samples=int(len(truth_codes)),
                        skipped=skipped,
                        exact=exact, per_part=per_part, action_l1=l1, action_l1_per_dim=l1_dim,
                        action_l1_normalized=l1_norm, oracle_action_l1=oracle_l1, checkpoint=policy.checkpoint)


def plot_report(reports: list[MotionReport], out: str) -> str:
    """Bar chart of exact and per-part motion accuracy per dataset."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = ["exact", *CODE_FIELDS]
    fig, ax = plt.subplots(figsize=(8, 4))
    width = 0.8 / max(len(reports), 1)
    for i, report in enumerate(reports):
        if report.exact is None:
            continue
        values = [report.exact] + [report.per_part[n] for n in CODE_FIELDS]
        ax.bar(np.arange(len(names)) + i * width, values, width, label=f"{report.dataset} ({report.samples} steps)")
    ax.set_xticks(np.arange(len(names)) + width * (len(reports) - 1) / 2, names)
    ax.set_ylim(0, 1)
    ax.set_ylabel("accuracy vs labeler")
    ax.set_title("Generated motion vs labeler labels (held-out)")
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(out, dpi=130)
    plt.close(fig)
    return out
