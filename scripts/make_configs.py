"""Regenerate ``configs/``: every run the code defines, as a file one can read, copy and run.

    python scripts/make_configs.py            # (re)write configs/
    python scripts/make_configs.py --check    # exit 1 naming every file that differs from the registry

* ``configs/train/NAME.json``: each preset of the one training registry (``train/presets.py``,
  ``motionvla train --list``), resolved, in the shape a run saves as ``WORKDIR/config.json``;
  ``motionvla train --config FILE [--dotted.override VALUE ...]`` runs it.
* ``configs/experiment/metaworld-MODE.json``: the Meta-World experiment's modes (``experiment/config.py``);
  ``motionvla experiment metaworld --config FILE --out OUT`` runs one.
* ``configs/data/NAME.json``: example declarations of one's own datasets (RLDS and LeRobot v3, docs/own_data.md);
  ``MOTIONVLA_DATASET_SPECS=configs/data`` makes their names known to every command.

The files are generated, never edited by hand: ``tests/test_configs.py`` fails when one differs from what the
registry resolves, so a preset and its file cannot drift apart.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"

# One's own data, declared (docs/own_data.md): an RLDS arm with quaternion deltas and a -1 = open gripper, and a
# LeRobot v3 SO-100 with euler deltas and a 0..100 gripper.
DATA_EXAMPLES = {
    "my_arm": {
        "name": "my_arm", "format": "rlds", "versions": ["1.0.0"], "fps": 10,
        "image_key": "observation/image", "instruction_key": "language_instruction",
        "action": {"key": "action", "encoding": "delta", "rotation": "quaternion", "position_at": 0,
                   "rotation_at": 3, "gripper_at": 7, "gripper": {"range": [-1, 1], "open": "low"}},
        "state": {"key": "observation/state", "rotation": "quaternion", "position_at": 0, "rotation_at": 3},
    },
    "my_so100": {
        "name": "my_so100", "format": "lerobot", "fps": 10, "image_key": "observation.images.front",
        "action": {"key": "action", "encoding": "delta", "rotation": "euler", "position_at": 0, "rotation_at": 3,
                   "gripper_at": 6, "gripper": {"range": [0, 100], "open": "high"}},
        "state": {"key": "observation.state", "rotation": "euler", "position_at": 0, "rotation_at": 3},
    },
}


def text(data: dict) -> str:
    """The one spelling of a config file (what ``train()`` also writes as ``WORKDIR/config.json``)."""
    return json.dumps(data, indent=2) + "\n"


def files() -> dict[str, str]:
    """``{path under configs/: content}`` for every shipped file, from the registries as they are now."""
    from motionvla_jax.experiment.config import PRESETS
    from motionvla_jax.train import presets

    out = {f"train/{name}.json": text(presets.get(name).to_dict()) for name in presets.names()}
    out.update({f"experiment/metaworld-{mode}.json": text(config.to_dict()) for mode, config in PRESETS.items()})
    out.update({f"data/{name}.json": text(declaration) for name, declaration in DATA_EXAMPLES.items()})
    return out


def differences(root: Path = CONFIGS) -> list[str]:
    """One line per file under ``root`` that is missing, stale or no longer generated."""
    wanted = files()
    present = {p.relative_to(root).as_posix() for p in root.rglob("*.json")} if root.is_dir() else set()
    out = [f"configs/{p}: missing" for p in sorted(set(wanted) - present)]
    out += [f"configs/{p}: no preset defines it any more" for p in sorted(present - set(wanted))]
    out += [f"configs/{p}: differs from the registry" for p in sorted(present & set(wanted))
            if (root / p).read_text() != wanted[p]]
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="only report files that differ; exit 1 if any")
    parser.add_argument("--out", type=Path, default=CONFIGS, help="the configs directory (default: configs/)")
    args = parser.parse_args(argv)
    if args.check:
        problems = differences(args.out)
        print("\n".join(problems) or f"{args.out}: up to date")
        return 1 if problems else 0
    from motionvla_jax.atomic import write_text

    wanted = files()
    for stale in (p for p in args.out.rglob("*.json") if p.relative_to(args.out).as_posix() not in wanted):
        stale.unlink()
    for path, content in wanted.items():
        write_text(args.out / path, content)
    print(f"{args.out}: {len(wanted)} files")
    return 0


if __name__ == "__main__":
    sys.exit(main())
