"""Prismatic / MiniVLA / OpenVLA-HF checkpoints -> our VLA, against PyTorch on the same weights.

The references are transformers' ``Dinov2WithRegistersModel`` and ``SiglipVisionModel`` (exact GELU, as timm runs
them), a ``torch.nn.Sequential`` projector laid out as Prismatic's ``FusedMLPProjector`` and transformers'
``Qwen2ForCausalLM``, all with random weights. timm itself cannot be imported here: every timm release imports
torchvision at import time, and PyPI's torchvision does not load beside this torch 2.13.0 wheel. So the test renames
the reference towers' weights into timm's names itself (``timm_names``: fused qkv, ``no_embed_class`` position table,
``reg_token``, ``ls{1,2}.gamma``), independently of the importer's tables, assembles the Prismatic checkpoint from
them, imports it, and compares patch features (second-to-last block), projector outputs and LLM logits.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

from motionvla_jax.convert import prismatic, prismatic_verify, timm_vit  # noqa: E402
from motionvla_jax.convert.mapping import MappingError  # noqa: E402

TOL = 1e-4


def dino_reference(width, heads, depth, mlp, registers, image, patch, seed):
    torch.manual_seed(seed)
    cfg = transformers.Dinov2WithRegistersConfig(
        hidden_size=width, num_hidden_layers=depth, num_attention_heads=heads, mlp_ratio=mlp // width,
        num_register_tokens=registers, image_size=image, patch_size=patch, layerscale_value=0.5, hidden_act="gelu")
    model = transformers.Dinov2WithRegistersModel(cfg).eval()
    with torch.no_grad():  # random, not the init constants, in every tensor the mapping moves
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    return model


def siglip_reference(width, heads, depth, mlp, image, patch, seed):
    torch.manual_seed(seed)
    cfg = transformers.SiglipVisionConfig(hidden_size=width, num_hidden_layers=depth, num_attention_heads=heads,
                                          intermediate_size=mlp, image_size=image, patch_size=patch, hidden_act="gelu")
    model = transformers.SiglipVisionModel(cfg).eval()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    return model


def timm_names(model, role: str) -> dict[str, torch.Tensor]:
    """A transformers tower's weights under timm's VisionTransformer names (what Prismatic's featurizers hold)."""
    sd = {k: v.detach().clone() for k, v in model.state_dict().items()}
    out = {}
    if role == "dino":
        pos = sd["embeddings.position_embeddings"]
        out["cls_token"] = sd["embeddings.cls_token"] + pos[:, :1]  # timm no_embed_class: CLS carries no position
        out["pos_embed"] = pos[:, 1:]
        out["reg_token"] = sd["embeddings.register_tokens"]
        out["patch_embed.proj.weight"] = sd["embeddings.patch_embeddings.projection.weight"]
        out["patch_embed.proj.bias"] = sd["embeddings.patch_embeddings.projection.bias"]
        out["norm.weight"], out["norm.bias"] = sd["layernorm.weight"], sd["layernorm.bias"]
        # transformers 5 names the attention projections q/k/v/o_proj at run time (saved files keep the old names)
        layer, q, k, v, o = ("encoder.layer.{i}.", "attention.q_proj", "attention.k_proj", "attention.v_proj",
                             "attention.o_proj")
        norms = {"norm1": "norm1", "norm2": "norm2"}
        depth = model.config.num_hidden_layers
    else:
        out["pos_embed"] = sd["embeddings.position_embedding.weight"][None]
        out["patch_embed.proj.weight"] = sd["embeddings.patch_embedding.weight"]
        out["patch_embed.proj.bias"] = sd["embeddings.patch_embedding.bias"]
        out["norm.weight"], out["norm.bias"] = sd["post_layernorm.weight"], sd["post_layernorm.bias"]
        for name, value in sd.items():  # the attention-pool head, which Prismatic never runs
            if name.startswith("head."):
                out["attn_pool." + name[len("head."):]] = value
        layer, q, k, v, o = ("encoder.layers.{i}.", "self_attn.q_proj", "self_attn.k_proj", "self_attn.v_proj",
                             "self_attn.out_proj")
        norms = {"norm1": "layer_norm1", "norm2": "layer_norm2"}
        depth = model.config.num_hidden_layers
    for i in range(depth):
        h, b = layer.format(i=i), f"blocks.{i}."
        for kind in ("weight", "bias"):
            out[b + f"attn.qkv.{kind}"] = torch.cat([sd[h + f"{x}.{kind}"] for x in (q, k, v)], dim=0)
            out[b + f"attn.proj.{kind}"] = sd[h + f"{o}.{kind}"]
            for fc in ("fc1", "fc2"):
                out[b + f"mlp.{fc}.{kind}"] = sd[h + f"mlp.{fc}.{kind}"]
            for ours, theirs in norms.items():
                out[b + f"{ours}.{kind}"] = sd[h + f"{theirs}.{kind}"]
        if role == "dino":
            out[b + "ls1.gamma"] = sd[h + "layer_scale1.lambda1"]
            out[b + "ls2.gamma"] = sd[h + "layer_scale2.lambda1"]
    return out


def qwen_reference(hidden, heads, kv_heads, head_dim, layers, mlp, vocab, tied, seed):
    torch.manual_seed(seed)
    cfg = transformers.Qwen2Config(hidden_size=hidden, num_attention_heads=heads, num_key_value_heads=kv_heads,
                                   head_dim=head_dim, num_hidden_layers=layers, intermediate_size=mlp, vocab_size=vocab,
                                   tie_word_embeddings=tied, rope_theta=1e6, rms_norm_eps=1e-6)
    cfg._attn_implementation = "eager"
    return transformers.Qwen2ForCausalLM(cfg).eval()


def projector_reference(vision_dim, llm_dim, seed):
    """Prismatic's FusedMLPProjector: ``self.projector = nn.Sequential(Linear, GELU, Linear, GELU, Linear)``."""
    torch.manual_seed(seed)
    return torch.nn.Sequential(torch.nn.Linear(vision_dim, 4 * vision_dim), torch.nn.GELU(),
                               torch.nn.Linear(4 * vision_dim, llm_dim), torch.nn.GELU(),
                               torch.nn.Linear(llm_dim, llm_dim)).eval()


class Reference:
    """The PyTorch model: towers, projector, LLM; ``checkpoint()`` its Prismatic-layout ``model`` dict."""

    def __init__(self, *, image, patch, dino, siglip, llm, seed=0):
        self.image = image
        self.dino = dino_reference(image=image, patch=patch, seed=seed, **dino)
        self.siglip = siglip_reference(image=image, patch=patch, seed=seed + 1, **siglip)
        self.llm = qwen_reference(seed=seed + 2, **llm)
        self.projector = projector_reference(dino["width"] + siglip["width"], llm["hidden"], seed + 3)
        self.registers = dino["registers"]
        self.heads = {"dino": dino["heads"], "siglip": siglip["heads"], "llm": llm["heads"]}

    def checkpoint(self, modules=("vision_backbone", "projector", "llm_backbone")) -> dict:
        parts = {
            "vision_backbone": {**{f"dino_featurizer.{k}": v for k, v in timm_names(self.dino, "dino").items()},
                                **{f"siglip_featurizer.{k}": v for k, v in timm_names(self.siglip, "siglip").items()}},
            "projector": {f"projector.{k}": v.detach().clone() for k, v in self.projector.state_dict().items()},
            "llm_backbone": {f"llm.{k}": v.detach().clone() for k, v in self.llm.state_dict().items()},
        }
        return {"model": {m: parts[m] for m in modules}}

    def forward(self, images: np.ndarray, tokens: np.ndarray) -> dict[str, np.ndarray]:
        from motionvla_jax.models.vision import IMAGENET_MEAN, IMAGENET_STD, INCEPTION_MEAN, INCEPTION_STD

        def pixels(mean, std):
            x = (images.astype(np.float64) / 255.0 - np.asarray(mean)) / np.asarray(std)
            return torch.from_numpy(x.astype(np.float32).transpose(0, 3, 1, 2).copy())

        with torch.no_grad():
            dino = self.dino(pixels(IMAGENET_MEAN, IMAGENET_STD), output_hidden_states=True).hidden_states[-2]
            dino = dino[:, 1 + self.registers:]
            siglip = self.siglip(pixels(INCEPTION_MEAN, INCEPTION_STD), output_hidden_states=True).hidden_states[-2]
            patches = self.projector(torch.cat([dino, siglip], dim=-1))
            embeds = self.llm.get_input_embeddings()(torch.from_numpy(tokens.astype(np.int64)))
            joint = torch.cat([embeds[:, :1], patches, embeds[:, 1:]], dim=1)  # Prismatic: after the first token
            logits = self.llm(inputs_embeds=joint).logits
        return {"dino": dino.numpy(), "siglip": siglip.numpy(), "projector": patches.numpy(), "logits": logits.numpy()}


def save_run(run: Path, checkpoint: dict, *, config: dict | None = None, statistics: dict | None = None) -> Path:
    (run / "checkpoints").mkdir(parents=True, exist_ok=True)
    torch.save(checkpoint, run / "checkpoints" / "step-000010-epoch-00-loss=1.0000.pt")
    if config is not None:
        (run / "config.json").write_text(json.dumps(config))
    if statistics is not None:
        (run / "dataset_statistics.json").write_text(json.dumps(statistics))
    return run


# Three odd configs (transformers' DINOv2 takes an integer MLP ratio): grids 4x4 / 6x6 / 3x3, odd widths and head counts, registers 4 / 2 / 1, GQA and MHA, tied and
# untied heads, and one LLM with a "-pure" vocabulary (151680 rows) that the import grows to 151936.
ODD = [
    dict(image=28, patch=7, dino=dict(width=24, heads=2, depth=3, mlp=48, registers=4),
         siglip=dict(width=20, heads=4, depth=3, mlp=36),
         llm=dict(hidden=24, heads=3, kv_heads=1, head_dim=8, layers=2, mlp=40, vocab=151936, tied=True)),
    dict(image=30, patch=5, dino=dict(width=36, heads=3, depth=2, mlp=108, registers=2),
         siglip=dict(width=30, heads=5, depth=4, mlp=44),
         llm=dict(hidden=40, heads=5, kv_heads=5, head_dim=8, layers=1, mlp=56, vocab=151936, tied=False)),
    dict(image=42, patch=14, dino=dict(width=32, heads=4, depth=4, mlp=64, registers=1),
         siglip=dict(width=48, heads=6, depth=2, mlp=60),
         llm=dict(hidden=48, heads=6, kv_heads=2, head_dim=8, layers=3, mlp=64, vocab=151680, tied=True)),
]


@pytest.mark.parametrize("case", range(len(ODD)))
def test_import_matches_pytorch_at_odd_configs(tmp_path, case):
    ref = Reference(seed=10 * case, **ODD[case])
    run = save_run(tmp_path / "run", ref.checkpoint())
    imported = prismatic.import_checkpoint(run, heads=ref.heads)
    cfg = imported.config
    assert (cfg.dino.depth, cfg.siglip.depth, cfg.llm.layers) == (ODD[case]["dino"]["depth"],
                                                                  ODD[case]["siglip"]["depth"], ODD[case]["llm"]["layers"])
    assert cfg.llm.vocab == 151936 and (cfg.action_begin, cfg.num_action_tokens) == (151665, 256)
    rng = np.random.default_rng(case)
    images = rng.integers(0, 256, (2, ref.image, ref.image, 3), dtype=np.uint8)
    tokens = rng.integers(0, ODD[case]["llm"]["vocab"], (2, 5), dtype=np.int32)
    columns = prismatic_verify.compared_columns(ODD[case]["llm"]["vocab"], cfg.llm.vocab)
    diffs = prismatic_verify.compare(prismatic_verify.ours(imported, images, tokens), ref.forward(images, tokens), columns=columns)
    assert max(diffs.values()) <= TOL, diffs
    if ODD[case]["llm"]["vocab"] < 151936:  # the grown rows (action ids among them) hold the mean embedding
        table = np.asarray(imported.state["llm"]["embed_tokens"]["embedding"][...])
        mean = ref.llm.get_input_embeddings().weight.detach().numpy().mean(axis=0)
        np.testing.assert_allclose(table[151665:151921], np.broadcast_to(mean, (256, mean.shape[0])), atol=1e-3)
        assert any("151680 -> 151936" in note for note in imported.notes)


def test_verify_command_prints_the_largest_difference(tmp_path, capsys):
    from motionvla_jax import cli

    ref = Reference(seed=3, **ODD[0])
    heads = ",".join(f"{k}={v}" for k, v in ref.heads.items())
    run = save_run(tmp_path / "run", ref.checkpoint())
    assert cli.main(["convert", "verify", str(run), "--heads", heads]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert line.startswith(f"prismatic {run}: max abs diff") and "<= tolerance 1.0e-04" in line, line


def _zeros(shape):
    """A full-size tensor that costs no memory: every element is the same float."""
    return np.broadcast_to(np.zeros((), np.float32), shape)


def published_shapes() -> dict[str, np.ndarray]:
    """``prism-qwen25-extra-dinosiglip-224px+0_5b`` with towers, as timm 224 px + HF Qwen2.5-0.5B lay them out."""
    out = {}
    for prefix, width, depth, mlp, regs in (("vision_backbone.dino_featurizer.", 1024, 24, 4096, 4),
                                            ("vision_backbone.siglip_featurizer.", 1152, 27, 4304, 0)):
        out[prefix + "patch_embed.proj.weight"] = _zeros((width, 3, 14, 14))
        out[prefix + "patch_embed.proj.bias"] = _zeros((width,))
        out[prefix + "pos_embed"] = _zeros((1, 256, width))
        out[prefix + "norm.weight"] = out[prefix + "norm.bias"] = _zeros((width,))
        if regs:
            out[prefix + "cls_token"], out[prefix + "reg_token"] = _zeros((1, 1, width)), _zeros((1, regs, width))
        else:
            out[prefix + "attn_pool.latent"] = _zeros((1, 1, width))
        for i in range(depth):
            b = f"{prefix}blocks.{i}."
            shapes = {"norm1.weight": (width,), "norm1.bias": (width,), "norm2.weight": (width,),
                      "norm2.bias": (width,), "attn.qkv.weight": (3 * width, width), "attn.qkv.bias": (3 * width,),
                      "attn.proj.weight": (width, width), "attn.proj.bias": (width,), "mlp.fc1.weight": (mlp, width),
                      "mlp.fc1.bias": (mlp,), "mlp.fc2.weight": (width, mlp), "mlp.fc2.bias": (width,)}
            if regs:
                shapes.update({"ls1.gamma": (width,), "ls2.gamma": (width,)})
            out.update({b + k: _zeros(s) for k, s in shapes.items()})
    for k, (rows, cols) in enumerate(((8704, 2176), (896, 8704), (896, 896))):
        out[f"projector.projector.{2 * k}.weight"], out[f"projector.projector.{2 * k}.bias"] = (
            _zeros((rows, cols)), _zeros((rows,)))
    p = "llm_backbone.llm."
    out[p + "model.embed_tokens.weight"] = out[p + "lm_head.weight"] = _zeros((151936, 896))
    out[p + "model.norm.weight"] = _zeros((896,))
    for i in range(24):
        b = f"{p}model.layers.{i}."
        shapes = {"input_layernorm.weight": (896,), "post_attention_layernorm.weight": (896,),
                  "self_attn.q_proj.weight": (896, 896), "self_attn.q_proj.bias": (896,),
                  "self_attn.k_proj.weight": (128, 896), "self_attn.k_proj.bias": (128,),
                  "self_attn.v_proj.weight": (128, 896), "self_attn.v_proj.bias": (128,),
                  "self_attn.o_proj.weight": (896, 896), "mlp.gate_proj.weight": (4864, 896),
                  "mlp.up_proj.weight": (4864, 896), "mlp.down_proj.weight": (896, 4864)}
        out.update({b + k: _zeros(s) for k, s in shapes.items()})
    return out


def test_published_dinosiglip_224_shapes_map_onto_the_0_5b_preset():
    """Shape-level only: a forward pass of the full-size towers is too slow for a CPU test."""
    from motionvla_jax.models.vla import VLAConfig

    config = {"vla": {"base_vlm": "prism-qwen25-extra-dinosiglip-224px+0_5b"}}
    source = prismatic.Source("published", prismatic.PRISMATIC, prismatic.DictReader(published_shapes(), "published"),
                              config, None)
    cfg, parts = prismatic.plan(source)
    assert cfg == VLAConfig.preset("0.5b") and parts == ["dino", "siglip", "projector", "llm"]
    values = prismatic.map_tensors(source, cfg, parts)
    # the feature blocks (0-based 22 of 24 and 25 of 27) are the last ones mapped
    assert values["vision.dino.blocks.22.attn.q_proj.kernel"].shape == (1024, 1024)
    assert "vision.dino.blocks.23.attn.q_proj.kernel" not in values
    assert values["vision.siglip.blocks.25.mlp.fc1.kernel"].shape == (1152, 4304)
    assert "vision.siglip.blocks.26.mlp.fc1.kernel" not in values
    assert values["projector.fc1.kernel"].shape == (2176, 8704)
    assert values["llm.embed_tokens.embedding"].shape == (151936, 896)


def test_export_then_import_round_trips_and_openvla_hf_layout_imports_the_same(tmp_path):
    from motionvla_jax.convert.mapping import flat_params
    from motionvla_jax.convert.safetensors_io import write_safetensors

    ref = Reference(seed=5, **ODD[1])
    imported = prismatic.import_checkpoint(save_run(tmp_path / "run", ref.checkpoint()), heads=ref.heads)
    flat = {k: np.asarray(v) for k, v in flat_params(imported.state).items()}
    prismatic.export_prismatic(imported.config, imported.state, tmp_path / "export", vision=True,
                               statistics={"d": {"action": {"q01": [0.0] * 7}}})
    again = prismatic.import_checkpoint(tmp_path / "export")  # heads and depth from the exported config.json
    assert again.config == imported.config
    for name, value in flat_params(again.state).items():
        np.testing.assert_array_equal(np.asarray(value), flat[name], err_msg=name)
    blob = torch.load(tmp_path / "export" / "checkpoints" / "latest-checkpoint.pt", weights_only=True)
    assert set(blob["model"]) == {"vision_backbone", "projector", "llm_backbone"}
    assert "projector.0.weight" in blob["model"]["projector"]
    # OpenVLA's HF layout of the same weights: featurizer / fused_featurizer, scale_factor, fc1..3, language_model.
    ckpt = ref.checkpoint()["model"]
    tensors = {}
    for name, value in ckpt["vision_backbone"].items():
        name = name.replace("dino_featurizer.", "featurizer.").replace("siglip_featurizer.", "fused_featurizer.")
        tensors["vision_backbone." + name.replace(".gamma", ".scale_factor")] = value.numpy()
    for k, layer in enumerate(("0", "2", "4")):
        for kind in ("weight", "bias"):
            tensors[f"projector.fc{k + 1}.{kind}"] = ckpt["projector"][f"projector.{layer}.{kind}"].numpy()
    tensors.update({"language_model." + n[len("llm."):]: v.numpy() for n, v in ckpt["llm_backbone"].items()})
    hf = tmp_path / "openvla-hf"
    write_safetensors(tensors, hf)
    text = {"num_attention_heads": ref.heads["llm"], "model_type": "qwen2", "rope_theta": 1e6}
    (hf / "config.json").write_text(json.dumps({
        "architectures": ["OpenVLAForActionPrediction"], "model_type": "openvla", "use_fused_vision_backbone": True,
        "text_config": text, "norm_stats": {"bridge_orig": {"action": {"q01": [-1.0] * 7, "q99": [1.0] * 7}}}}))
    hf_imported = prismatic.import_checkpoint(hf, heads={"dino": ref.heads["dino"], "siglip": ref.heads["siglip"]})
    assert hf_imported.layout == "openvla" and hf_imported.config == imported.config
    assert list(hf_imported.statistics) == ["bridge_orig"]
    for name, value in flat_params(hf_imported.state).items():
        np.testing.assert_array_equal(np.asarray(value), flat[name], err_msg=name)


def test_bad_checkpoints_are_one_line(tmp_path, capsys):
    ref = Reference(seed=7, **ODD[0])
    run = save_run(tmp_path / "run", ref.checkpoint())
    with pytest.raises(prismatic.PrismaticFormatError, match="attention heads .* pass --heads llm=N"):
        prismatic.import_checkpoint(run, heads={"dino": 2, "siglip": 4})
    vlm = save_run(tmp_path / "vlm", ref.checkpoint(("projector", "llm_backbone")))
    with pytest.raises(prismatic.PrismaticFormatError, match="holds no dino tower .* --dino-dir"):
        prismatic.import_checkpoint(vlm, heads=ref.heads)
    bad = ref.checkpoint()
    bad["model"]["projector"]["projector.4.bias"] = torch.zeros(3)
    with pytest.raises(MappingError, match=r"projector\.4\.bias.*shape \(3,\)"):
        prismatic.import_checkpoint(save_run(tmp_path / "bad", bad), heads=ref.heads)
    (tmp_path / "code").mkdir()
    with open(tmp_path / "code" / "x.pt", "wb") as fh:  # a pickle that would run code: refused, never executed
        import pickle

        pickle.dump({"model": {"projector": timm_vit.MappingError("payload")}}, fh)
    from motionvla_jax import cli

    capsys.readouterr()
    assert cli.main(["convert", "import-prismatic", str(tmp_path / "code" / "x.pt"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "refused: not loadable with weights_only=True" in err.strip().splitlines()[-1]
    assert not (tmp_path / "o").exists()
    (tmp_path / "code" / "damaged.pt").write_bytes(b"not a checkpoint")  # neither a zip nor a pickle
    assert cli.main(["convert", "import-prismatic", str(tmp_path / "code" / "damaged.pt"), "--out",
                     str(tmp_path / "o")]) == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert "damaged.pt: not a torch checkpoint" in last and "Traceback" not in last
