"""FLOPs of a train step from the model's shapes, and the peak FLOP/s of a device, for MFU.

The count is analytic (the usual 2 x params x tokens per matmul pass, plus attention scores and the logits at the
gathered targets); XLA's own cost analysis counts a scanned layer's loop body once, so it cannot be trusted for
scanned models. Backward passes cost twice the forward; frozen vision towers get only their forward pass.
"""

from __future__ import annotations

import time

from motionvla_jax.train.config import TrainConfig

# Dense bf16 peak FLOP/s per chip (vendor figures) by jax device_kind prefix.
PEAK_FLOPS = {
    "NVIDIA H200": 989e12,
    "NVIDIA H100": 989e12,
    "NVIDIA A100": 312e12,
    "NVIDIA L4": 121e12,
    "NVIDIA A10": 125e12,
    "TPU v4": 275e12,
    "TPU v5 lite": 197e12,
    "TPU v5e": 197e12,
    "TPU v5p": 459e12,
    "TPU v5": 459e12,
    "TPU v6 lite": 918e12,
    "TPU v6e": 918e12,
}


def _vit_forward(cfg, batch: int) -> float:
    tokens = cfg.num_patches + getattr(cfg, "num_prefix_tokens", 0)
    per_layer = 2 * tokens * (4 * cfg.width * cfg.width + 2 * cfg.width * cfg.mlp) + 4 * tokens * tokens * cfg.width
    patch = 2 * cfg.num_patches * cfg.patch_size * cfg.patch_size * 3 * cfg.width
    return batch * (cfg.depth * per_layer + patch)


def step_flops(config: TrainConfig) -> float:
    """FLOPs of one training step at the config's global batch (forward + backward, all micro-batches)."""
    m, b = config.model, config.batch_size
    llm = m.llm
    seq = m.num_patches + config.data.seq_len
    q, kv = llm.heads * llm.head_dim, llm.kv_heads * llm.head_dim
    matmul = llm.hidden * (2 * q + 2 * kv) + 3 * llm.hidden * llm.mlp
    attention = 2 * seq * q  # scores + weighted values per token, causal (half of 2 x 2 x seq x q)
    targets = config.max_targets or config.data.seq_len
    llm_forward = b * (llm.layers * seq * (2 * matmul + attention) + 2 * targets * llm.hidden * llm.vocab)
    # every camera's patches through the towers and the projector; the state token's projector is negligible
    images = b * m.num_cameras
    projector = 2 * images * m.patches_per_image * (m.vision_width * llm.hidden + 2 * llm.hidden * llm.hidden)
    vision = _vit_forward(m.dino, images) + _vit_forward(m.siglip, images)
    vision_factor = 1 if m.freeze == "vision" else 3
    return 3 * (llm_forward + projector) + vision_factor * vision


def measured_matmul_peak(devices=None, size: int = 1024, seconds: float = 0.5) -> float:
    """FLOP/s of jitted float32 matmuls, one per device of ``devices`` at once (default: the first device): the
    stand-in peak on a CPU, where host-platform devices share the machine's cores."""
    import jax
    import jax.numpy as jnp
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    devices = list(devices) if devices is not None else jax.devices()[:1]
    sharding = NamedSharding(Mesh(devices, ("d",)), PartitionSpec("d"))
    a = jax.device_put(jax.random.normal(jax.random.key(0), (len(devices), size, size), jnp.float32), sharding)
    f = jax.jit(lambda x: x @ x, out_shardings=sharding)
    f(a).block_until_ready()
    runs, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        f(a).block_until_ready()
        runs += 1
    return 2 * len(devices) * size**3 * runs / (time.perf_counter() - start)


def peak_flops(devices) -> tuple[float, str]:
    """``(peak FLOP/s of all ``devices`` together, where it came from)``: the vendor table per chip, or on a CPU a
    matmul measured on every device at once (host devices share the cores, so their peaks do not add up)."""
    device = devices[0]
    kind = getattr(device, "device_kind", "")
    for prefix, peak in sorted(PEAK_FLOPS.items(), key=lambda kv: -len(kv[0])):
        if kind.startswith(prefix):
            return peak * len(devices), f"{prefix} bf16 peak x {len(devices)}"
    import jax

    local = [d for d in devices if d.process_index == jax.process_index()]  # other hosts measure their own
    peak = measured_matmul_peak(local) * len(devices) / len(local)
    return peak, f"measured f32 matmuls on {len(local)} {kind or device.platform} device(s) per process"
