"""The plan on paper: a roofline of one compiled train step on named hardware, and the hours of the paper's runs.

No accelerator is needed: the AOT check (``train.aot``) compiles the real step for the hardware's device count on
CPU host devices, which fixes the partitioning, so the collectives XLA inserted and their sizes are the ones the
accelerator would run. From them and the step's FLOPs and bytes:

- compute time  = FLOPs per device / the chip's dense bf16 peak,
- memory time   = bytes accessed per device / the chip's HBM bandwidth,
- network time  = bytes each device sends in the step's collectives (ring algorithms: all-gather and all-to-all
  send (n-1)/n of their result, reduce-scatter (n-1) times its result, all-reduce twice (n-1)/n, over a group of
  n) / the per-direction link bandwidth (half the vendor's bidirectional figure),
- step time     = max(compute, memory) + network (nothing overlapped: an upper bound on the time, so the MFU is a
  lower bound), MFU = the model's FLOPs / (step time x peak).

XLA's cost analysis counts each loop body once (the layer stack is one ``scan``, the micro-batches another loop),
so FLOPs are the analytic count (``train.flops``) and the bytes are the larger of XLA's count and the weights' own
traffic (``weight_traffic``), both lower bounds (activations are left out of the second); collectives inside a
``while`` loop are multiplied by its known trip count, read from the compiled program. Peak figures are the
vendors' published numbers (``HARDWARE``); docs/training.md lists them with sources.
"""

from __future__ import annotations

import dataclasses
import math
import re

@dataclasses.dataclass(frozen=True)
class Chip:
    name: str
    bf16_flops: float  # dense (no sparsity), per chip
    hbm_bytes_per_s: float
    link_bytes_per_s: float  # the vendor's per-chip interconnect figure (bidirectional, all links)
    scale_out_bytes_per_s: float  # between nodes, per chip (GPUs beyond one 8-GPU node), bidirectional
    node: int  # chips that share the fast interconnect
    source: str

    @property
    def link_per_direction(self) -> float:
        return self.link_bytes_per_s / 2


HARDWARE = {
    # NVIDIA H100 SXM5 datasheet: 989 TFLOP/s bf16 dense (1979 with sparsity), HBM3 3.35 TB/s, NVLink 900 GB/s;
    # between DGX H100 nodes one 400 Gb/s ConnectX-7 port per GPU.
    "h100": Chip("H100 SXM", 989e12, 3.35e12, 900e9, 100e9, 8, "NVIDIA H100 Tensor Core GPU datasheet"),
    # NVIDIA A100 SXM4 80 GB datasheet: 312 TFLOP/s bf16 dense, HBM2e 2.039 TB/s, NVLink 600 GB/s; DGX A100 nodes
    # one 200 Gb/s HDR port per GPU.
    "a100": Chip("A100 SXM 80GB", 312e12, 2.039e12, 600e9, 50e9, 8, "NVIDIA A100 Tensor Core GPU "
                 "datasheet"),
    # Google Cloud TPU v5p: 459 TFLOP/s bf16, HBM2e 2765 GB/s, ICI 4800 Gbps per chip (= 600 GB/s; a 3D torus: the
    # whole slice is one fast domain).
    "v5p": Chip("TPU v5p", 459e12, 2.765e12, 600e9, 600e9, 1 << 30, "Google Cloud TPU v5p "
                "documentation"),
}


class HardwareError(ValueError):
    """A --hardware name this table does not know."""


def parse_hardware(text: str) -> tuple[Chip, int]:
    """``h100x8``, ``a100x16`` (GPUs), ``v5p-64`` (Google's slice name: TensorCores, two per chip, so 32 chips)
    -> (chip, number of chips)."""
    match = re.fullmatch(r"(h100|a100)x(\d+)|(v5p)-(\d+)", text.strip().lower())
    if not match:
        raise HardwareError(f"--hardware {text!r}: expected h100xN, a100xN or v5p-N (e.g. h100x8, v5p-64)")
    if match.group(1):
        count = int(match.group(2))
        chip = HARDWARE[match.group(1)]
    else:
        cores = int(match.group(4))
        if cores < 2 or cores % 2:
            raise HardwareError(f"--hardware {text!r}: a v5p slice has an even number of TensorCores (v5p-8: 4 chips)")
        count, chip = cores // 2, HARDWARE["v5p"]
    if count < 1:
        raise HardwareError(f"--hardware {text!r}: needs at least one chip")
    return chip, count


_DTYPE_BYTES = {"pred": 1, "s8": 1, "u8": 1, "s16": 2, "u16": 2, "f16": 2, "bf16": 2, "s32": 4, "u32": 4, "f32": 4,
                "s64": 8, "u64": 8, "f64": 8, "c64": 8, "c128": 16, "f8e4m3fn": 1, "f8e5m2": 1}
_COLLECTIVES = ("all-gather", "reduce-scatter", "all-reduce", "all-to-all", "collective-permute")
_INSTRUCTION = re.compile(r"^\s*(?:ROOT\s+)?%?[\w.\-]+\s*=\s*(.*?)\s([a-z][a-z0-9\-]*)\((.*)$")
_HEADER = re.compile(r"^(ENTRY\s+)?%?([\w.\-]+)\s.*\{\s*$")


def _shape_bytes(shape: str) -> list[int]:
    return [_DTYPE_BYTES.get(dtype, 4) * math.prod(int(d) for d in dims.split(",") if d)
            for dtype, dims in re.findall(r"\b([a-z]+\d*[a-z0-9]*)\[([\d,]*)\]", shape)]


def _group_size(rest: str, devices: int) -> int:
    """Devices in each replica group: the mesh form ``mesh['axis_0'=8,'axis_1'=2] {'axis_0'}`` (the product of
    the named axes), the iota form ``[groups,size]<=[...]`` or the listed form ``{{0,1,...},...}``."""
    meshed = re.search(r"replica_groups=mesh\[([^\]]*)\]\s*\{([^}]*)\}", rest)
    if meshed:
        sizes = dict(re.findall(r"'([^']+)'=(\d+)", meshed.group(1)))
        return math.prod(int(sizes[a]) for a in re.findall(r"'([^']+)'", meshed.group(2)) if a in sizes)
    iota = re.search(r"replica_groups=\[(\d+),(\d+)\]", rest)
    if iota:
        return int(iota.group(2))
    listed = re.search(r"replica_groups=\{\{([\d,]*)\}", rest)
    if listed:
        return len([x for x in listed.group(1).split(",") if x])
    return devices


def collective_bytes(hlo_text: str, devices: int) -> dict[str, float]:
    """Bytes each device sends per step, per collective kind, in a compiled (SPMD-partitioned) HLO module's text:
    every collective's result size by the ring factor of its group, times the trip counts of the loops around it."""
    computations: dict[str, list[tuple[str, str, str]]] = {}
    entry = None
    current = None
    for line in hlo_text.splitlines():
        header = _HEADER.match(line)
        if header and not line.startswith(" "):
            current = header.group(2)
            computations[current] = []
            if header.group(1):
                entry = current
            continue
        if current is None:
            continue
        instruction = _INSTRUCTION.match(line)
        if instruction:
            computations[current].append(instruction.groups())
    if entry is None:
        raise ValueError("no ENTRY computation in the HLO text")

    multiplier: dict[str, float] = {}

    def visit(name: str, times: float, depth: int = 0) -> None:
        if name not in computations or depth > 64:
            return
        multiplier[name] = multiplier.get(name, 0.0) + times
        for _, opcode, rest in computations[name]:
            trip = 1.0
            if opcode == "while":
                found = re.search(r'known_trip_count"?\s*[:=]\s*\{\s*"?n"?\s*[:=]\s*"?(\d+)', rest)
                trip = float(found.group(1)) if found else 1.0
                body = re.search(r"body=%?([\w.\-]+)", rest)
                if body:
                    visit(body.group(1), times * trip, depth + 1)
                continue
            for called in re.findall(r"(?:to_apply|calls|branch_computations)=\{?%?([\w.\-]+)", rest):
                if opcode not in ("all-reduce", "reduce-scatter", "reduce", "reduce-window", "scatter", "sort",
                                  "select-and-scatter", "map"):
                    visit(called, times, depth + 1)

    visit(entry, 1.0)
    out = {kind: 0.0 for kind in _COLLECTIVES}
    for name, times in multiplier.items():
        for shape, opcode, rest in computations[name]:
            kind = opcode.removesuffix("-start")
            if kind not in _COLLECTIVES or opcode.endswith("-done"):
                continue
            sizes = _shape_bytes(shape)
            if not sizes:
                continue
            # async starts return (operands, results): the results are the second half
            size = float(sum(sizes[len(sizes) // 2:]) if opcode.endswith("-start") and len(sizes) > 1 else sum(sizes))
            n = max(_group_size(rest, devices), 1)
            factor = {"all-gather": (n - 1) / n, "all-to-all": (n - 1) / n, "reduce-scatter": float(n - 1),
                      "all-reduce": 2 * (n - 1) / n, "collective-permute": 1.0}[kind]
            out[kind] += times * size * factor
    return out


@dataclasses.dataclass(frozen=True)
class Roofline:
    hardware: str
    chips: int
    compute_s: float
    memory_s: float
    network_s: float
    model_flops: float  # the whole job's analytic FLOPs per step
    peak_flops: float  # all chips

    @property
    def step_s(self) -> float:
        return max(self.compute_s, self.memory_s) + self.network_s

    @property
    def mfu(self) -> float:
        return self.model_flops / (self.step_s * self.peak_flops)

    @property
    def bound(self) -> str:
        parts = {"compute": self.compute_s, "memory": self.memory_s, "network": self.network_s}
        return max(parts, key=parts.get)


def roofline(chip: Chip, chips: int, *, model_flops: float, bytes_per_device: float,
             collectives: dict[str, float]) -> Roofline:
    """The roofline of one step: ``model_flops`` for the whole job (spread evenly over ``chips``),
    ``bytes_per_device`` of HBM traffic, ``collectives`` bytes sent per device (``collective_bytes``)."""
    link = chip.link_per_direction if chips <= chip.node else chip.scale_out_bytes_per_s / 2
    return Roofline(hardware=f"{chips} x {chip.name}", chips=chips, compute_s=model_flops / chips / chip.bf16_flops,
                    memory_s=bytes_per_device / chip.hbm_bytes_per_s, network_s=sum(collectives.values()) / link,
                    model_flops=model_flops, peak_flops=chip.bf16_flops * chips)


def weight_traffic(params: int, devices: int, micro_batches: int, *, compute_bytes: int = 2) -> float:
    """HBM bytes per device per step that the weights alone cost under FSDP: every micro-batch reads all of them in
    the compute dtype three times (forward, the rematerialized forward, backward), and the AdamW update reads this
    device's shard of fp32 params, grads and both moments and writes params and moments (28 bytes per parameter)."""
    return micro_batches * 3 * params * compute_bytes + 28 * params / devices


def run_hours(flops_per_step: float, steps: int, chip: Chip, chips: int, mfu: float) -> float:
    """Wall-clock hours of ``steps`` steps of ``flops_per_step`` (whole job) at ``mfu`` on ``chips`` chips."""
    if not 0 < mfu <= 1:
        raise ValueError(f"MFU {mfu} outside (0, 1]")
    return flops_per_step * steps / (chips * chip.bf16_flops * mfu) / 3600
