"""CPU step time of LoRA finetuning against full finetuning, on the tiny preset and one real batch.

    .venv/bin/python benchmarks/lora_step.py [--steps 20] [--rounds 3] [--preset tiny-finetune-libero_spatial]

Both configs are compiled once (the real jitted train step of ``train.loop.Trainer``: same batch, same mesh), then
timed in alternating rounds of ``--steps`` steps each, so load from other processes on the machine hits both alike;
the median step of each is printed with the ratio LoRA / full. The batch comes from the real pipeline on a fixture
dataset in LIBERO's schema. What LoRA saves: the weight gradients and AdamW update of the frozen base (the tiny
model's 151,936 x 64 embedding dominates those); what it adds: the adapters' small matmuls in both passes.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import tempfile
import time


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="tiny-finetune-libero_spatial")
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()

    import jax
    import jax.numpy as jnp

    from motionvla_jax.data import fixtures
    from motionvla_jax.data.pipeline import build_pipeline
    from motionvla_jax.data.sharding import to_global
    from motionvla_jax.progress import progress
    from motionvla_jax.train import presets
    from motionvla_jax.train import state as st
    from motionvla_jax.train.loop import Trainer, build_mesh, data_config, init_params

    with tempfile.TemporaryDirectory() as data_dir:
        fixtures.write_fixture("libero_spatial_no_noops", data_dir, num_episodes=2, seed=0, num_steps=(10, 12))
        runs = {}
        for label, name in (("full", args.preset), ("lora", f"{args.preset}-lora")):
            base = presets.get(name)
            config = base.replace(data=dataclasses.replace(base.data, data_dir=data_dir))
            pipeline = build_pipeline(data_config(config))
            mesh = build_mesh(config)
            trainer = Trainer(config, mesh, len(pipeline.datasets))
            trainer.set_statistics([pipeline.statistics[n]["action"] for n in pipeline.datasets])
            trainable, rest = init_params(config, trainer.parts, trainer.shardings)
            runs[label] = dict(trainer=trainer, trainable=trainable, rest=rest, mesh=mesh,
                               opt=trainer.init_opt_state(trainable), batch=to_global(next(iter(pipeline)), mesh),
                               times=[], trainable_params=st.count(trainable))

        def run(entry, steps: int, record: bool) -> None:
            trainer = entry["trainer"]
            with jax.set_mesh(entry["mesh"]):
                for i in range(steps):
                    start = time.perf_counter()
                    entry["trainable"], entry["opt"], metrics = trainer.step_fn(
                        entry["trainable"], entry["rest"], entry["opt"], jnp.asarray(i, jnp.int32), entry["batch"],
                        trainer.table)
                    jax.block_until_ready((entry["trainable"], metrics))
                    if record:
                        entry["times"].append(time.perf_counter() - start)

        for entry in runs.values():
            run(entry, 2, record=False)  # compile and warm up
        with progress(total=args.rounds * 2 * args.steps, desc="timing", unit="step") as bar:
            for _ in range(args.rounds):
                for entry in runs.values():
                    run(entry, args.steps, record=True)
                    bar.update(args.steps)

    medians = {label: statistics.median(entry["times"]) for label, entry in runs.items()}
    for label, entry in runs.items():
        print(f"{label}: median step {medians[label] * 1e3:.1f} ms over {len(entry['times'])} steps "
              f"({entry['trainable_params'] / 1e6:.3f} M trainable params)")
    print(f"ratio lora / full: {medians['lora'] / medians['full']:.2f}")


if __name__ == "__main__":
    main()
