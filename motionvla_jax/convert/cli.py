"""`motionvla convert ...`: import Hugging Face checkpoints, verify them against transformers, export.

Nothing heavy is imported at module level; each handler imports what it needs.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

from motionvla_jax import flags


def register(subparsers):
    """The `convert` group; returns its subcommands so ``motionvla_jax.cli`` can add the train room's
    import-prismatic / export-prismatic (they write training runs)."""
    parser = subparsers.add_parser("convert", help="convert Hugging Face checkpoints to and from our format")
    commands = parser.add_subparsers(dest="command", required=True)

    imp = commands.add_parser("import-hf", help="HF safetensors dir -> orbax params + model_config.json")
    imp.add_argument("hf_dir", help="directory with config.json and model.safetensors (or an index + shards)")
    imp.add_argument("--out", required=True, help="output directory (created; must not hold params/ yet)")
    imp.add_argument(
        "--action-tokens", type=flags.non_negative_int, default=0, metavar="N",
        help="qwen2 only: set N rows from --action-begin on to the mean embedding (0 = leave the vocabulary)",
    )
    imp.add_argument("--action-begin", type=flags.non_negative_int, default=151665,
                     help="first action token id (default 151665)")
    imp.add_argument("--rows", type=flags.positive_int, default=None,
                     help="qwen2 only: embedding rows after resize (default: keep)")
    imp.add_argument(
        "--image-size", type=flags.positive_int, default=None, metavar="PX",
        help="siglip/dinov2 only: resample the position embedding once to this input size (e.g. 224 for a 518 px "
             "DINOv2 checkpoint; default: the checkpoint's own size)",
    )
    imp.set_defaults(func=_import_hf)

    ver = commands.add_parser("verify", help="compare our forward pass with transformers on random inputs")
    ver.add_argument("hf_dir", help="HF checkpoint directory (config.json + safetensors) to compare against, a "
                                    "Prismatic / MiniVLA run or .pt, or an OpenVLA HF directory")
    ver.add_argument("--tol", type=flags.non_negative_float, default=None,
                     help="max abs difference allowed (default: per kind)")
    ver.add_argument("--seed", type=flags.seed, default=0, help="seed of the random inputs (default 0)")
    ver.add_argument("--heads", default=None, metavar="llm=N,dino=N,siglip=N",
                     help="Prismatic / OpenVLA checkpoints: see import-prismatic")
    ver.set_defaults(func=_verify)

    tiny = commands.add_parser("tiny-hf", help="write a tiny random Qwen2 checkpoint in the HF layout (config.json + "
                                               "model.safetensors) to try import-hf/verify/export-hf on")
    tiny.add_argument("out", help="output directory (created; must not hold a checkpoint yet)")
    tiny.add_argument("--seed", type=int, default=0, help="random init seed (default 0)")
    tiny.set_defaults(func=_tiny_hf)

    exp = commands.add_parser("export-hf", help="our qwen2 checkpoint (import-hf output) -> HF safetensors")
    exp.add_argument("ckpt_dir", help="directory written by import-hf")
    exp.add_argument("--out", required=True, help="output directory for config.json + safetensors")
    exp.add_argument("--max-shard-mb", type=flags.positive_float, default=None,
                     help="split into shards of at most this many MiB (> 0; default: one file)")
    exp.set_defaults(func=_export_hf)
    return commands


def _detect(hf_dir: str):
    from motionvla_jax.convert import detect_kind, kind_module
    from motionvla_jax.convert.qwen2 import read_hf_config

    kind = detect_kind(read_hf_config(hf_dir), source=os.path.join(hf_dir, "config.json"))
    return kind, kind_module(kind)


def _import_hf(args: argparse.Namespace) -> int:
    from motionvla_jax.convert import save_converted

    start = time.perf_counter()
    kind, module = _detect(args.hf_dir)
    print(f"[1/3] {args.hf_dir}: detected {kind}; reading tensors", file=sys.stderr)
    if args.image_size is not None and kind == "qwen2":
        raise ValueError(f"{args.hf_dir}: --image-size applies to siglip/dinov2 checkpoints, not {kind}")
    options = {} if args.image_size is None else {"image_size": args.image_size}
    config, state = module.import_hf(args.hf_dir, **options)
    print(f"[2/3] mapped every tensor ({time.perf_counter() - start:.1f}s)", file=sys.stderr)
    if args.action_tokens or args.rows is not None:
        if kind != "qwen2":
            raise ValueError(f"{args.hf_dir}: --action-tokens/--rows apply to qwen2 checkpoints, not {kind}")
        from motionvla_jax.convert.qwen2 import resize_vocab

        rows = config.vocab if args.rows is None else args.rows
        ids = range(args.action_begin, args.action_begin + args.action_tokens)
        config, state, report = resize_vocab(config, state, rows=rows, init_ids=ids)
        print(f"      {report.summary()}", file=sys.stderr)
    out = save_converted(args.out, kind, config, state, source=os.path.abspath(args.hf_dir))
    print(f"[3/3] wrote {out} ({time.perf_counter() - start:.1f}s)", file=sys.stderr)
    print(json.dumps({"kind": kind, "out": out}))
    return 0


# A Qwen2 small enough to write, import and verify in seconds (2 layers, 64 wide, GQA, a 512-token vocabulary).
TINY_QWEN2 = dict(hidden=64, layers=2, heads=4, kv_heads=2, head_dim=16, mlp=128, vocab=512)


def _tiny_hf(args: argparse.Namespace) -> int:
    from flax import nnx

    from motionvla_jax.convert.qwen2 import export_hf
    from motionvla_jax.models.qwen2 import Qwen2, QwenConfig

    if os.path.exists(os.path.join(args.out, "config.json")):
        raise ValueError(f"{args.out}: already holds a checkpoint (config.json); name a new directory")
    cfg = QwenConfig(**TINY_QWEN2)
    files = export_hf(cfg, nnx.state(Qwen2(cfg, rngs=nnx.Rngs(args.seed)), nnx.Param), args.out)
    print(json.dumps({"out": os.path.abspath(args.out), "files": files}))
    return 0


def _verify(args: argparse.Namespace) -> int:
    try:  # the reference forward pass is transformers' PyTorch model
        import torch  # noqa: F401
    except ImportError:
        raise ValueError(f"{args.hf_dir}: convert verify compares against transformers' PyTorch model and needs "
                         "PyTorch: pip install -e \".[torch]\" (the test install has it)") from None
    from motionvla_jax.convert import prismatic_cli

    if prismatic_cli.is_prismatic(args.hf_dir):
        return prismatic_cli.verify(args)
    kind, module = _detect(args.hf_dir)
    tol = args.tol if args.tol is not None else getattr(module, "VERIFY_TOLERANCE", 1e-4)
    diff = module.verify(args.hf_dir, seed=args.seed)
    ok = diff <= tol
    print(f"{kind} {args.hf_dir}: max abs diff {diff:.3e} ({'<=' if ok else '>'} tolerance {tol:.1e})")
    return 0 if ok else 1


def _export_hf(args: argparse.Namespace) -> int:
    from motionvla_jax.convert import load_converted
    from motionvla_jax.convert.qwen2 import QwenConfig, abstract_state, export_hf

    config_path = os.path.join(args.ckpt_dir, "model_config.json")
    if not os.path.exists(config_path):
        raise FileNotFoundError(f"{config_path} not found (not an import-hf output)")
    from motionvla_jax.convert import read_converted_config

    meta = read_converted_config(config_path)
    if meta.get("kind") != "qwen2":
        raise ValueError(f"{config_path}: export-hf supports qwen2 checkpoints, this one is {meta.get('kind')!r}")
    try:
        cfg = QwenConfig.from_dict(meta["config"])
    except (TypeError, ValueError) as err:
        raise ValueError(f"{config_path}: 'config' is not a valid qwen2 config ({err})") from None
    _, _, state = load_converted(args.ckpt_dir, abstract_state(cfg))
    shard = None if args.max_shard_mb is None else max(1, int(args.max_shard_mb * 2**20))
    files = export_hf(cfg, state, args.out, max_shard_bytes=shard, source=os.path.join(args.ckpt_dir, "params"))
    print(json.dumps({"out": os.path.abspath(args.out), "files": files}))
    return 0
