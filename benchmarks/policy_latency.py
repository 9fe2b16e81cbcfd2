"""Control steps per second of the Policy against HF PyTorch ``generate`` on the same weights and prompt, in one run.

    .venv/bin/python benchmarks/policy_latency.py [--configs tiny mid] [--steps 10] [--threads 0]

For each config the LLM is a random HF ``Qwen2ForCausalLM`` (real 151936-row vocabulary, tied), imported into our
VLA with ``convert.qwen2.import_hf`` + ``load_parts``, so both sides hold identical weights; the vision towers are the
tiny 28 px ones (the LLM dominates). One control step of ours is the full ``Policy.infer``: image preparation, vision
towers, projector, prefill, grammar-constrained decode of the motion phrase, the forced assistant header and 7
action ids, parsing and de-normalization. The baseline is HF ``generate`` (greedy, unconstrained, full-vocabulary
logits, KV cache) of the same number of tokens from the same prefill embeddings (image patches + prompt, computed
once by our VLA and given as ``inputs_embeds``): the LLM part only, so the baseline does strictly less work.
Also measured: the motion-override step (7 action tokens only) on both sides. Goal: ours >= 2x HF.
Medians of interleaved runs (ours, HF, ours, HF, ...) after a warm-up (compile); torch runs at its best of 1 and 2
threads from a short trial (``--threads 1`` pins both to one core).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # idle torch OpenMP threads would spin and slow JAX down
sys.path.insert(0, str(Path(__file__).parent))
from model_step import _timed_torch_best  # noqa: E402  (one home for the timing helpers)

CONFIGS = {
    "tiny": dict(hidden=64, layers=2, heads=4, kv_heads=2, mlp=128),
    "mid": dict(hidden=512, layers=8, heads=8, kv_heads=2, mlp=1536),
    "0.5b": dict(hidden=896, layers=24, heads=14, kv_heads=2, mlp=4864),
}
DATASET = "libero_spatial_no_noops"
STATS = {DATASET: {"action": {"q01": [-0.9] * 6 + [0.0], "q99": [0.9] * 6 + [1.0], "min": [-1.0] * 6 + [0.0],
                              "max": [1.0] * 6 + [1.0], "mask": [True] * 6 + [False]}}}
INSTRUCTION = "pick up the black bowl between the plate and the ramekin and place it on the plate"


def build(name: str, image_size: int):
    """(policy, hf_model, vla) with the same LLM weights on both sides."""
    import jax
    import torch
    import transformers
    from flax import nnx

    from motionvla_jax.convert import qwen2 as cq
    from motionvla_jax.data.pipeline_config import PipelineConfig
    from motionvla_jax.models.vision import ViTConfig
    from motionvla_jax.models.vla import VLA, VLAConfig, load_parts
    from motionvla_jax.policy import Policy

    c = CONFIGS[name]
    hf_cfg = transformers.Qwen2Config(
        vocab_size=151936, hidden_size=c["hidden"], intermediate_size=c["mlp"], num_hidden_layers=c["layers"],
        num_attention_heads=c["heads"], num_key_value_heads=c["kv_heads"], tie_word_embeddings=True,
        rope_theta=1e6, attn_implementation="sdpa")
    torch.manual_seed(0)
    hf_model = transformers.Qwen2ForCausalLM(hf_cfg).eval()
    with tempfile.TemporaryDirectory() as tmp:
        hf_model.save_pretrained(tmp)
        cfg, state = cq.import_hf(tmp)
    vla_cfg = VLAConfig(cfg, ViTConfig.preset("dinov2-tiny").replace(image_size=image_size),
                        ViTConfig.preset("siglip-tiny").replace(image_size=image_size), action_begin=151665)
    vla = nnx.jit(lambda: VLA(vla_cfg, rngs=nnx.Rngs(0)))()
    load_parts(vla, llm=(cfg, state))
    jax.block_until_ready(nnx.state(vla))
    data = PipelineConfig(datasets=(DATASET,), data_dir="", stage="finetune", image_size=image_size, augment=False,
                          seq_len=112)
    return Policy(vla, data, STATS), hf_model, vla


def hf_embeds(policy, vla, image, motion=None):
    """The prefill embeddings of one step (patches + prompt, unpadded) as a torch tensor."""
    import jax.numpy as jnp
    import numpy as np
    import torch

    ids = policy.prompt_ids(INSTRUCTION, motion)
    pixels = policy.prepare_image(image)[None]
    embeds, _ = vla.prefill_embeds(jnp.asarray(pixels), jnp.asarray(ids[None]), jnp.asarray([len(ids)]))
    return torch.from_numpy(np.array(embeds, np.float32))


def run(name: str, args) -> dict:
    import numpy as np
    import torch

    print(f"[{name}] building", file=sys.stderr)
    policy, hf_model, vla = build(name, args.image_size)
    image = np.random.default_rng(0).integers(0, 256, (256, 256, 3), dtype=np.uint8)
    steer = "move forward down, close gripper"
    first = policy.infer(image, INSTRUCTION)
    n_motion = int(len(policy.builder.tokenizer.encode(first.motion, add_special_tokens=False)) + 1
                   + len(policy.grammar.tail_ids) + 7)
    steer_call = lambda: policy.infer(image, INSTRUCTION, motion=steer)  # noqa: E731
    steer_call()
    compiles = policy.compiled_programs()

    def hf(embeds, new):
        def call():
            with torch.no_grad():
                return hf_model.generate(inputs_embeds=embeds, attention_mask=torch.ones(embeds.shape[:2],
                                         dtype=torch.long), max_new_tokens=new, min_new_tokens=new, do_sample=False,
                                         eos_token_id=None, pad_token_id=0)
        return call

    full_embeds, steer_embeds = hf_embeds(policy, vla, image), hf_embeds(policy, vla, image, steer)
    hf_full, hf_steer = hf(full_embeds, n_motion), hf(steer_embeds, 7)
    # torch's best thread count, from a short trial of each
    _, threads = _timed_torch_best(hf_full, 3, f"{name} hf thread trial", args.threads == 0)
    torch.set_num_threads(threads)
    # Interleaved runs (ours, HF, ours, HF, ...): the load on a shared machine drifts within minutes, so
    # alternating keeps both sides under the same conditions; medians of each.
    times = {k: [] for k in ("ours", "hf", "ours_override", "hf_override")}
    for i in range(args.steps):
        for key, fn in (("ours", lambda: policy.infer(image, INSTRUCTION)), ("hf", hf_full),
                        ("ours_override", steer_call), ("hf_override", hf_steer)):
            t0 = time.perf_counter()
            fn()
            times[key].append(time.perf_counter() - t0)
        print(f"  {name} round {i + 1}/{args.steps}: " + ", ".join(f"{k} {1e3 * v[-1]:.1f} ms"
                                                                     for k, v in times.items()), file=sys.stderr)
    ours, hf_s = statistics.median(times["ours"]), statistics.median(times["hf"])
    ours_override, hf_override = statistics.median(times["ours_override"]), statistics.median(times["hf_override"])
    threads_o = threads
    row = dict(config=name, tokens=n_motion, motion=first.motion, ours_hz=1 / ours, hf_hz=1 / hf_s,
               ratio=hf_s / ours, ours_override_hz=1 / ours_override, hf_override_hz=1 / hf_override,
               ratio_override=hf_override / ours_override, hf_threads=(threads, threads_o), compiles=compiles,
               prompt_tokens=len(policy.prompt_ids(INSTRUCTION)), patches=vla.config.num_patches)
    print(f"{name:5s} motion+action ({n_motion} tokens): policy {row['ours_hz']:7.1f} steps/s | HF generate "
          f"{row['hf_hz']:7.1f} steps/s ({threads} threads) | ratio {row['ratio']:.2f}x (goal >= 2x)")
    print(f"{name:5s} override (7 action tokens): policy {row['ours_override_hz']:7.1f} steps/s | HF generate "
          f"{row['hf_override_hz']:7.1f} steps/s ({threads_o} threads) | ratio {row['ratio_override']:.2f}x; "
          f"compiled programs {compiles}")
    return row


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--configs", nargs="+", default=["tiny", "mid"], choices=sorted(CONFIGS))
    parser.add_argument("--steps", type=int, default=10, help="timed control steps per measurement (median)")
    parser.add_argument("--image-size", type=int, default=28, help="tower input size (tiny towers, default 28)")
    parser.add_argument("--threads", type=int, default=0, choices=(0, 1),
                        help="1 pins XLA and torch to one core; 0 (default) lets both use the machine")
    args = parser.parse_args()
    if args.threads == 1:
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
        import torch

        torch.set_num_threads(1)
    import jax

    print(f"device: {jax.devices()[0].device_kind} x{jax.device_count()}; {os.cpu_count()} CPUs; load average "
          f"{os.getloadavg()[0]:.1f} at start; {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}")
    rows = [run(name, args) for name in args.configs]
    print(f"load average {os.getloadavg()[0]:.1f} at end")
    print("| config | tokens / step | policy steps/s | HF generate steps/s | ratio | override policy | override HF "
          "| ratio |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['config']} | {r['tokens']} | {r['ours_hz']:.1f} | {r['hf_hz']:.1f} | {r['ratio']:.2f}x | "
              f"{r['ours_override_hz']:.1f} | {r['hf_override_hz']:.1f} | {r['ratio_override']:.2f}x |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
