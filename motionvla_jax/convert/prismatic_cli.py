"""Prismatic / MiniVLA / OpenVLA-HF checkpoints on the `motionvla convert` command line: telling the layouts
apart, the ``--heads`` option and `convert verify`. Nothing heavy at module level.

The commands that write or read a training run (`convert import-prismatic`, `export-prismatic`) live in
``train.prismatic_cli``: runs are the train room's, and convert never imports upward.
"""

from __future__ import annotations

import argparse
from pathlib import Path

HEADS_HELP = "attention heads where the run config names no known backbone (tensors do not hold them)"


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
