"""`motionvla convert import-prismatic` (alias `import-openvla`), `export-prismatic`, and `convert verify` of a
Prismatic / MiniVLA / OpenVLA-HF checkpoint. Registered by ``convert.cli``; nothing heavy at module level.

The import writes a step-0 training run (``train.imported``) so the result feeds ``train --init.kind checkpoint``,
``serve`` and ``analyze`` as it is; reading and writing runs is the train room's, imported lazily here.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from motionvla_jax import flags

HEADS_HELP = "attention heads where the run config names no known backbone (tensors do not hold them)"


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


def parse_heads(text: str | None) -> dict[str, int]:
    """``"llm=14,dino=16"`` -> ``{"llm": 14, "dino": 16}``; one ``ValueError`` line naming the bad part."""
    out = {}
    for part in filter(None, (p.strip() for p in (text or "").split(","))):
        name, sep, value = part.partition("=")
        if not sep or name.strip() not in ("llm", "dino", "siglip") or not value.strip().isdigit() or int(value) < 1:
            raise ValueError(f"--heads: expected llm=N, dino=N, siglip=N (N >= 1), got {part!r}")
        out[name.strip()] = int(value)
    return out


def is_prismatic(path: str) -> bool:
    """A ``.pt`` file, a run directory with ``checkpoints/``, or an OpenVLA HF directory."""
    from motionvla_jax.convert.prismatic_files import is_openvla_dir

    p = Path(path)
    return p.suffix == ".pt" or (p / "checkpoints").is_dir() or p.name == "checkpoints" or is_openvla_dir(p)


def verify(args: argparse.Namespace) -> int:
    from motionvla_jax.convert import prismatic_verify

    diffs = prismatic_verify.verify(args.hf_dir, seed=args.seed, heads=parse_heads(getattr(args, "heads", None)))
    tol = args.tol if args.tol is not None else prismatic_verify.VERIFY_TOLERANCE
    worst = max(diffs.values())
    ok = worst <= tol
    parts = ", ".join(f"{k} {v:.1e}" for k, v in diffs.items())
    print(f"prismatic {args.hf_dir}: max abs diff {worst:.3e} ({'<=' if ok else '>'} tolerance {tol:.1e}; {parts})")
    return 0 if ok else 1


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
