"""`motionvla data inspect DATASET`: show records exactly as the pipeline feeds them to the model.

Prints each sample's prompt with the loss-masked (target) tokens marked ``[[like this]]``, its motion code and
action, and writes its (augmented) image, so a person can check what the model is trained on.
"""

from __future__ import annotations

import argparse

from motionvla_jax import flags

TARGET_OPEN, TARGET_CLOSE = "[[", "]]"


def register_inspect(subparsers) -> None:
    parser = subparsers.add_parser("inspect", help="print decoded pipeline samples (targets marked) and save images")
    parser.add_argument("name", help="registered dataset name")
    parser.add_argument("--data-dir", required=True, help="tfds data dir holding NAME/VERSION/")
    parser.add_argument("--stage", default="finetune", choices=("pretrain", "finetune", "action_only"),
                        help="training stage whose prompt is built: pretrain (motion only), finetune (motion then "
                             "action, default) or action_only")
    parser.add_argument("-n", "--num-samples", type=flags.positive_int, default=3, help="how many samples to show (default 3)")
    parser.add_argument("--out-dir", default="inspect_out", help="where the images are written (default ./inspect_out)")
    parser.add_argument("--split", default="train", help="dataset split to read (default train)")
    parser.add_argument("--seq-len", type=flags.positive_int, default=128,
                        help="token sequence length; a prompt longer than this is skipped (default 128)")
    parser.add_argument("--seed", type=flags.seed, default=0, help="shuffle and augmentation seed (default 0)")
    parser.add_argument("--no-augment", action="store_true", help="evaluation images (plain resize)")
    parser.add_argument("--no-shuffle", action="store_true", help="episodes and steps in order")
    parser.add_argument("--statistics", help="dataset_statistics.json (default: computed once and cached)")
    parser.add_argument("--strict", action="store_true", help="fail on bad data instead of skipping it")
    parser.add_argument("--wrist-camera", action="store_true",
                        help="also feed the wrist camera (DatasetSpec.wrist_image_key) and write its image")
    parser.add_argument("--state", action="store_true",
                        help="also feed the proprio state (DatasetSpec.proprio_key) and print it normalized")
    parser.set_defaults(func=run_inspect)


def mark_targets(pieces: list[tuple[str, bool]]) -> str:
    """Joins decoded runs ``(text, is_target)``, wrapping target runs in ``[[ ]]``."""
    return "".join(f"{TARGET_OPEN}{text}{TARGET_CLOSE}" if target else text for text, target in pieces)


def decoded_runs(tokenizer, tokens, loss_mask) -> list[tuple[str, bool]]:
    """Consecutive tokens with the same mask value, decoded together (so multi-token words read normally)."""
    runs: list[tuple[str, bool]] = []
    start = 0
    for t in range(1, len(tokens) + 1):
        if t == len(tokens) or bool(loss_mask[t]) != bool(loss_mask[start]):
            runs.append((tokenizer.decode([int(i) for i in tokens[start:t]]), bool(loss_mask[start])))
            start = t
    return runs


def run_inspect(args: argparse.Namespace) -> int:
    from PIL import Image

    from motionvla_jax import atomic, motion
    from motionvla_jax.data import pipeline
    from motionvla_jax.tokens import ActionTokenizer, load_qwen_tokenizer

    if args.num_samples < 1:
        raise ValueError(f"-n must be >= 1, got {args.num_samples}")
    config = pipeline.PipelineConfig(
        datasets=(args.name,), data_dir=args.data_dir, stage=args.stage, batch_size=1, seq_len=args.seq_len,
        split=args.split, augment=not args.no_augment, seed=args.seed, shuffle=not args.no_shuffle,
        statistics_path=args.statistics, strict=args.strict, wrist_camera=args.wrist_camera, state=args.state)
    pipe = pipeline.build_pipeline(config, process_index=0, process_count=1)
    tokenizer = load_qwen_tokenizer(config.tokenizer_path)
    actions = ActionTokenizer()
    out_dir = atomic.ensure_dir(args.out_dir)
    it = iter(pipe)
    position = 0
    for i in range(args.num_samples):
        skipped_before = it.skips.total()
        batch = next(it)
        position += it.skips.total() - skipped_before  # records skipped at load time are not in the batch
        _, episode, step = (int(v) for v in pipe.rows[position])
        position += 1
        loaded, _ = pipe.loader.episode(0, episode)
        plan_signal = "differenced end-effector states" if loaded.states is not None else "the actions"
        n = int(batch.lengths[0])
        tokens, mask = batch.tokens[0, :n], batch.loss_mask[0, :n]
        image_path = out_dir / f"{args.name}_{i}.png"
        with atomic.atomic_path(image_path, ".png") as tmp:
            Image.fromarray(batch.images[0]).save(tmp, format="PNG")
        action_ids = tokens[actions.is_action(tokens)]
        print(f"--- sample {i}: dataset {args.name}, episode {episode}, step {step}, {n}/{config.seq_len} tokens, "
              f"{int(mask.sum())} targets")
        print(f"motion code {batch.motion_codes[0].tolist()} = {motion.code_to_text(batch.motion_codes[0])!r}")
        print(f"  (the labeler's input: {plan_signal}, scaled by that signal's own q01/q99, not by the action's)")
        print(f"action, normalized as tokenized (OpenVLA bounds: 2 (a - q01) / (q99 - q01) - 1 clipped to [-1, 1], "
              f"gripper raw; 0 is the middle of [q01, q99], not 'no motion', so its signs need not match the motion "
              f"words) {[round(float(v), 4) for v in batch.actions[0]]}")
        if action_ids.size:
            bins = [round(float(v), 4) for v in actions.decode(action_ids)]
            print(f"action tokens {action_ids.tolist()} -> bins {bins}")
        print(f"image {image_path} ({batch.images.shape[1]}x{batch.images.shape[2]})")
        if batch.wrist_images is not None:
            wrist_path = out_dir / f"{args.name}_{i}_wrist.png"
            with atomic.atomic_path(wrist_path, ".png") as tmp:
                Image.fromarray(batch.wrist_images[0]).save(tmp, format="PNG")
            print(f"wrist image {wrist_path}")
        if batch.state is not None:
            print(f"state, normalized with the dataset's 'state' q01/q99 {[round(float(v), 4) for v in batch.state[0]]}")
        print(mark_targets(decoded_runs(tokenizer, tokens, mask)))
    it.close()
    print(f"targets are marked with double square brackets; {pipe.skips.summary()}")
    return 0
