"""`motionvla analyze embeddings | motion`: the paper's Fig. 3 and motion accuracy of a checkpoint.

Imports nothing heavy at module level.
"""

from __future__ import annotations

import json
from pathlib import Path


def register(subparsers) -> None:
    parser = subparsers.add_parser("analyze", help="analyses of a trained checkpoint (embeddings, motion accuracy)")
    commands = parser.add_subparsers(dest="command", required=True)

    emb = commands.add_parser("embeddings", help="PCA of action / motion-vocabulary / ordinary token embeddings "
                                                 "(the paper's Fig. 3) and the centroid gap")
    emb.add_argument("--checkpoint", required=True, help="training workdir or step directory")
    emb.add_argument("--compare", default=None, help="a second checkpoint drawn side by side")
    emb.add_argument("--out", required=True, help="output PNG; the numbers go to the same path with .json")
    emb.add_argument("--num-ordinary", type=int, default=1000, help="sampled ordinary tokens (default 1000)")
    emb.add_argument("--seed", type=int, default=0, help="seed of the ordinary-token sample (default 0)")
    emb.set_defaults(func=_embeddings)

    mot = commands.add_parser("motion", help="generated motion vs the labeler's labels on a held-out split, "
                                             "and action L1")
    mot.add_argument("--checkpoint", required=True, help="training workdir or step directory")
    mot.add_argument("--data-dir", required=True, help="RLDS data directory (DATA_DIR/NAME/VERSION)")
    mot.add_argument("--split", default=None, help="split to evaluate (default: the checkpoint's eval.split)")
    mot.add_argument("--datasets", nargs="*", default=None,
                     help="datasets to evaluate (default: every dataset of the checkpoint that has statistics)")
    mot.add_argument("--max-samples", type=int, default=256, help="steps per dataset, evenly spaced (default 256)")
    mot.add_argument("--batch-size", type=int, default=8, help="policy batch (default 8)")
    mot.add_argument("--no-oracle", action="store_true",
                     help="skip the action L1 with the labeler's motion given as override")
    mot.add_argument("--out", default=None, help="JSON report (a bar chart goes next to it as .png)")
    mot.set_defaults(func=_motion)


def _load_model(path: str):
    from motionvla_jax.train.checkpoint import load_inference

    return load_inference(path)


def _embeddings(args) -> int:
    from motionvla_jax.analysis import embeddings
    from motionvla_jax.tokens import load_qwen_tokenizer

    runs = [args.checkpoint] + ([args.compare] if args.compare else [])
    results = []
    for path in runs:
        ckpt = _load_model(path)
        tokenizer = load_qwen_tokenizer(ckpt.config.data.tokenizer_path)
        result = embeddings.analyze_model(ckpt.model, tokenizer, num_ordinary=args.num_ordinary, seed=args.seed)
        results.append((f"{ckpt.config.name} step {ckpt.step}", result, ckpt.path))
        print(f"{ckpt.path}: gap {result.gap:.3f} (PCA plane {result.gap_2d:.3f}, vs ordinary "
              f"{result.gap_ordinary:.3f})")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    embeddings.plot([(title, result) for title, result, _ in results], str(out))
    summary = [{"checkpoint": path, "title": title, **result.summary()} for title, result, path in results]
    out.with_suffix(".json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"wrote {out} and {out.with_suffix('.json')}")
    return 0


def _motion(args) -> int:
    import dataclasses

    from motionvla_jax.analysis import motion_eval
    from motionvla_jax.policy.policy import Policy

    ckpt = _load_model(args.checkpoint)
    split = args.split or getattr(getattr(ckpt.config, "eval", None), "split", None) or "val"
    datasets = args.datasets or [d for d in ckpt.config.data.datasets if d in ckpt.statistics]
    reports = []
    for name in datasets:
        policy = Policy(ckpt.model, ckpt.config, ckpt.statistics, unnorm_key=name, checkpoint=ckpt.path,
                        step=ckpt.step)
        pipe = motion_eval.held_out_pipeline(policy, args.data_dir, split)
        report = motion_eval.evaluate_motion(policy, pipe, max_samples=args.max_samples,
                                             batch_size=args.batch_size, oracle=not args.no_oracle)
        reports.append(report)
        _print(report)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps([dataclasses.asdict(r) for r in reports], indent=2) + "\n")
        if any(r.exact is not None for r in reports):
            motion_eval.plot_report(reports, str(out.with_suffix(".png")))
        print(f"wrote {out}")
    return 0


def _fmt(value) -> str:
    return "-" if value is None else f"{value:.3f}"


def _print(report) -> None:
    parts = "" if report.per_part is None else " ".join(f"{k} {v:.3f}" for k, v in report.per_part.items())
    print(f"{report.dataset} [{report.split}] {report.samples} steps ({report.skipped} skipped): motion exact "
          f"{_fmt(report.exact)} | {parts} | action L1 {_fmt(report.action_l1)} (normalized "
          f"{_fmt(report.action_l1_normalized)}, with labeler motion {_fmt(report.oracle_action_l1)})")
