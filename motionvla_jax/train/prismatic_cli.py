"""`motionvla convert import-prismatic` (alias `import-openvla`) and `export-prismatic`: a Prismatic / MiniVLA /
OpenVLA-HF checkpoint to a step-0 training run and back. Nothing heavy at module level.

These live in the train room because they write and read training runs (``train.imported``, ``train.checkpoint``)
so the result feeds ``train --init.kind checkpoint``, ``serve`` and ``analyze`` as it is; ``motionvla_jax.cli`` adds
them to the `convert` group, so convert itself never imports upward.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

from motionvla_jax import flags
from motionvla_jax.convert.prismatic_cli import HEADS_HELP, parse_heads


def register(commands) -> None:
    pri = commands.add_parser(
        "import-prismatic", aliases=["import-openvla"],
        help="Prismatic / MiniVLA run (or .pt) or OpenVLA HF dir -> a step-0 training run (train/serve/analyze read it)")
    pri.add_argument("path", help="Prismatic run directory, its checkpoints/*.pt, or an OpenVLA HF directory")
    pri.add_argument("--out", required=True, help="output workdir (created; must hold no checkpoints yet)")
    pri.add_argument("--heads", default=None, metavar="llm=N,dino=N,siglip=N", help=HEADS_HELP)
    pri.add_argument("--dino-dir", default=None, help="HF DINOv2-reg4 directory for a checkpoint without towers")
    pri.add_argument("--siglip-dir", default=None, help="HF SigLIP directory for a checkpoint without towers")
    pri.add_argument("--llm-dir", default=None, help="HF Qwen2.5 directory for an align checkpoint (projector only)")
    pri.add_argument("--image-size", type=flags.positive_int, default=None,
                     help="input size when the towers come from HF dirs")
    pri.add_argument("--stage", default="action_only", choices=("pretrain", "finetune", "action_only"),
                     help="prompt layout the model answers (MiniVLA/OpenVLA: action_only, no motion turn)")
    pri.set_defaults(func=import_prismatic)

    exp = commands.add_parser("export-prismatic", help="a training run -> Prismatic run dir (checkpoints/*.pt)")
    exp.add_argument("ckpt_dir", help="training workdir or WORKDIR/checkpoints/STEP")
    exp.add_argument("--out", required=True, help="output run directory")
    exp.add_argument("--vision", action="store_true",
                     help="also write vision_backbone (the blocks up to the feature block; see docs/models.md)")
    exp.set_defaults(func=export_prismatic)


def import_prismatic(args: argparse.Namespace) -> int:
    from motionvla_jax.convert import prismatic
    from motionvla_jax.train.imported import imported_config, write_run

    start = time.perf_counter()
    print(f"[1/3] {args.path}: reading tensors", file=sys.stderr)
    imported = prismatic.import_checkpoint(args.path, heads=parse_heads(args.heads), image_size=args.image_size,
                                           dino_dir=args.dino_dir, siglip_dir=args.siglip_dir, llm_dir=args.llm_dir)
    print(f"[2/3] {imported.layout} layout: mapped every tensor ({time.perf_counter() - start:.1f}s)", file=sys.stderr)
    for note in imported.notes:
        print(f"      {note}", file=sys.stderr)
    datasets = tuple(imported.statistics) or ("imported",)
    base = os.path.basename(os.path.normpath(args.path))
    name = "imported-" + "".join(c if c.isalnum() or c in "_.+-" else "-" for c in base)[:80]
    config = imported_config(imported.config, name=name, datasets=datasets, stage=args.stage)
    out = write_run(args.out, config, imported.state, imported.statistics)
    print(f"[3/3] wrote {out} ({time.perf_counter() - start:.1f}s)", file=sys.stderr)
    first = imported.config.action_begin
    print(json.dumps({"layout": imported.layout, "out": str(out), "datasets": list(imported.statistics),
                      "action_ids": [first, first + imported.config.num_action_tokens - 1]}))
    return 0


def export_prismatic(args: argparse.Namespace) -> int:
    from flax import nnx

    from motionvla_jax.convert.prismatic import export_prismatic as export
    from motionvla_jax.train.checkpoint import load_inference

    loaded = load_inference(args.ckpt_dir)
    files = export(loaded.config.model, nnx.state(loaded.model, nnx.Param), args.out, vision=args.vision,
                   statistics=loaded.statistics, model_id=loaded.config.name)
    print(json.dumps({"out": os.path.abspath(args.out), "files": files}))
    return 0
