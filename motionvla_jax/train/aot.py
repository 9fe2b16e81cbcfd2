"""Ahead-of-time check of a config: lower and compile its real train step on an abstract mesh, allocate nothing.

A config error (a batch the mesh does not divide, a mesh larger than the job) or an out-of-memory shows here,
before a pod is booked. On a CPU host the devices are XLA's host platform devices (``--devices N`` sets
``--xla_force_host_platform_device_count``), so the partitioning, the per-device argument and output sizes and the
step's FLOPs are the accelerator's; temporaries are the CPU compiler's (it fuses and schedules differently from the
GPU/TPU compilers, and has no bf16 matmul units, so treat them as an estimate, usually on the high side).

The report also lists every parameter the sharding rules wanted sharded and the mesh could not shard
(``parallel.rules.replication_report``), and, with ``--hardware h100x8`` (a100xN, v5p-N), the roofline of the
compiled step on that hardware and the hours of the paper's runs (``train.roofline``).
"""

from __future__ import annotations

import dataclasses
import time

import jax

from motionvla_jax.train.config import MESH_AXES, TrainConfig, TrainConfigError

GIB = 1024**3


@dataclasses.dataclass(frozen=True)
class AotReport:
    name: str
    devices: int
    mesh: dict[str, int]
    grad_accum: int
    params: int
    trainable: int
    argument_gib: float  # per device: params, optimizer state, batch
    output_gib: float
    temp_gib: float
    alias_gib: float  # donated buffers reused for outputs
    flops_per_step: float  # analytic, whole job
    xla_flops_per_device: float | None  # XLA's cost analysis (counts a scanned loop body once)
    compile_s: float
    replicated: tuple[str, ...] = ()  # parameters kept whole where the rules asked for sharding, one line each
    xla_bytes_per_device: float | None = None  # XLA's cost analysis "bytes accessed" (scan body once, as FLOPs)
    collectives: dict | None = None  # bytes each device sends per step, per collective kind (train.roofline)

    @property
    def peak_gib(self) -> float:
        """Arguments + outputs + temporaries - donated aliases: what one device must hold at once."""
        return self.argument_gib + self.output_gib + self.temp_gib - self.alias_gib

    def lines(self) -> list[str]:
        mesh = ",".join(f"{k}={v}" for k, v in self.mesh.items())
        return [
            f"{self.name} on {self.devices} devices (mesh {mesh}, {self.grad_accum} micro-batch(es) per step)",
            f"  params {self.params / 1e9:.3f} B ({self.trainable / 1e6:.1f} M trainable)",
            f"  per device: arguments {self.argument_gib:.2f} GiB, outputs {self.output_gib:.2f} GiB, "
            f"temporaries {self.temp_gib:.2f} GiB, donated {self.alias_gib:.2f} GiB -> peak {self.peak_gib:.2f} GiB",
            f"  step FLOPs {self.flops_per_step:.3e} (analytic, whole job)"
            + (f"; XLA cost analysis {self.xla_flops_per_device:.3e} per device" if self.xla_flops_per_device else ""),
            f"  lowered and compiled in {self.compile_s:.1f} s",
        ] + ([f"  replicated instead of sharded ({len(self.replicated)}):"] + [f"    {r}" for r in self.replicated]
             if self.replicated else ["  every parameter is sharded as the rules ask"])

    def plan(self, hardware: str) -> list[str]:
        """The roofline of this step on ``hardware`` and the hours of the paper's runs at the MFU it predicts."""
        from motionvla_jax.train import roofline as R

        chip, chips = R.parse_hardware(hardware)
        if chips != self.devices:
            raise TrainConfigError(f"--hardware {hardware} has {chips} chips; the step was compiled for "
                                   f"{self.devices} devices (give --devices {chips} or leave --devices out)")
        per_device = self.flops_per_step / self.devices
        counted = self.xla_bytes_per_device or 0.0  # XLA counts each loop body (layers, micro-batches) once
        weights = R.weight_traffic(self.params, self.devices, self.grad_accum)
        memory = max(counted, weights)
        roof = R.roofline(chip, chips, model_flops=self.flops_per_step, bytes_per_device=memory,
                          collectives=self.collectives or {})
        sent = ", ".join(f"{k} {v / 1e9:.2f} GB" for k, v in (self.collectives or {}).items() if v)
        lines = [f"roofline on {roof.hardware} ({chip.source}: {chip.bf16_flops / 1e12:.0f} TFLOP/s bf16 dense, "
                 f"HBM {chip.hbm_bytes_per_s / 1e12:.2f} TB/s, link {chip.link_bytes_per_s / 1e9:.0f} GB/s "
                 f"bidirectional per chip)",
                 f"  compute {roof.compute_s * 1e3:.1f} ms ({per_device:.3e} FLOPs per chip, analytic), memory "
                 f"{roof.memory_s * 1e3:.1f} ms ({memory / 1e9:.1f} GB per chip: the larger of XLA's "
                 f"{counted / 1e9:.1f} GB, loop bodies once, and the weights' traffic {weights / 1e9:.1f} GB)",
                 f"  network {roof.network_s * 1e3:.1f} ms ({sent or 'no collectives'} sent per chip, loops unrolled)",
                 f"  step {roof.step_s * 1e3:.1f} ms (max(compute, memory) + network, no overlap), {roof.bound}-bound, "
                 f"expected MFU {roof.mfu:.1%}",
                 f"  the paper's runs on {roof.hardware} at {roof.mfu:.1%} MFU:"]
        lines += [f"    {line}" for line in paper_runs(chip, chips, roof.mfu)]
        return lines


def paper_runs(chip, chips: int, mfu: float) -> list[str]:
    """Hours of motion pretraining (batch 2048) and finetuning (batch 512) at 0.5B, 1.5B and 3B, from the
    presets' steps and the analytic FLOPs per step, at ``mfu``."""
    from motionvla_jax.train import presets
    from motionvla_jax.train.flops import step_flops
    from motionvla_jax.train.roofline import run_hours

    out = []
    for size in ("0.5b", "1.5b", "3b"):
        for name in (f"{size}-pretrain-oxe7", f"{size}-finetune-libero_spatial"):
            config = presets.get(name)
            hours = run_hours(step_flops(config), config.steps, chip, chips, mfu)
            out.append(f"{name}: {config.steps} steps at batch {config.batch_size}: {hours:,.0f} h "
                       f"({hours / 24:.1f} days)")
    return out


def aot_check(config: TrainConfig, num_devices: int) -> AotReport:
    """Compiles ``config``'s train step for ``num_devices`` devices of this host and reports its footprint."""
    from motionvla_jax.parallel.mesh import make_mesh
    from motionvla_jax.train import state as st
    from motionvla_jax.train.flops import step_flops
    from motionvla_jax.train.loop import Trainer

    available = jax.devices()
    if num_devices > len(available):
        raise TrainConfigError(f"--devices {num_devices}: this process has {len(available)} devices (the CLI sets "
                               f"the host device count before jax starts; call aot_check after doing the same)")
    sizes = config.mesh.resolve(num_devices)
    accum = config.grad_accum(sizes[0] * sizes[1])
    mesh = make_mesh(sizes, MESH_AXES, available[:num_devices])
    start = time.perf_counter()
    trainer = Trainer(config, mesh, num_datasets=len(config.data.datasets))
    with jax.set_mesh(mesh):
        compiled = trainer.step_fn.lower(*trainer.abstract_args()).compile()
    elapsed = time.perf_counter() - start
    from motionvla_jax.parallel.rules import replication_report
    from motionvla_jax.train.roofline import collective_bytes

    replicated = tuple(r.line() for r in replication_report(trainer.parts.trainable, mesh)
                       + replication_report(trainer.parts.rest, mesh))
    memory = compiled.memory_analysis()
    cost = compiled.cost_analysis()
    if isinstance(cost, list):  # older jax returned one dict per program
        cost = cost[0] if cost else {}
    xla_flops = float(cost.get("flops", 0.0)) if cost else None
    xla_bytes = float(cost.get("bytes accessed", 0.0)) if cost else None
    return AotReport(
        name=config.name, devices=num_devices, mesh=dict(zip(MESH_AXES, sizes)), grad_accum=accum,
        params=st.count(trainer.abstract), trainable=st.count(trainer.abstract[0]),
        argument_gib=memory.argument_size_in_bytes / GIB, output_gib=memory.output_size_in_bytes / GIB,
        temp_gib=memory.temp_size_in_bytes / GIB, alias_gib=memory.alias_size_in_bytes / GIB,
        flops_per_step=step_flops(config), xla_flops_per_device=xla_flops or None, compile_s=elapsed,
        replicated=replicated, xla_bytes_per_device=xla_bytes or None,
        collectives=collective_bytes(compiled.as_text(), num_devices),
    )
