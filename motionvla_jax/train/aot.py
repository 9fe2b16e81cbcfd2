"""Ahead-of-time check of a config: lower and compile its real train step on an abstract mesh, allocate nothing.

A config error (a batch the mesh does not divide, a mesh larger than the job) or an out-of-memory shows here,
before a pod is booked. On a CPU host the devices are XLA's host platform devices (``--devices N`` sets
``--xla_force_host_platform_device_count``), so the partitioning, the per-device argument and output sizes and the
step's FLOPs are the accelerator's; temporaries are the CPU compiler's (it fuses and schedules differently from the
GPU/TPU compilers, and has no bf16 matmul units, so treat them as an estimate, usually on the high side).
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
        ]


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
    memory = compiled.memory_analysis()
    cost = compiled.cost_analysis()
    if isinstance(cost, list):  # older jax returned one dict per program
        cost = cost[0] if cost else {}
    xla_flops = float(cost.get("flops", 0.0)) if cost else None
    return AotReport(
        name=config.name, devices=num_devices, mesh=dict(zip(MESH_AXES, sizes)), grad_accum=accum,
        params=st.count(trainer.abstract), trainable=st.count(trainer.abstract[0]),
        argument_gib=memory.argument_size_in_bytes / GIB, output_gib=memory.output_size_in_bytes / GIB,
        temp_gib=memory.temp_size_in_bytes / GIB, alias_gib=memory.alias_size_in_bytes / GIB,
        flops_per_step=step_flops(config), xla_flops_per_device=xla_flops or None, compile_s=elapsed,
    )
