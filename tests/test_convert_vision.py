"""HF SigLIP / DINOv2-with-registers checkpoints -> our ViT: parity with transformers, position tables, errors."""

import json
import os

import numpy as np
import pytest
from flax import nnx

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

from motionvla_jax.convert import detect_kind  # noqa: E402
from motionvla_jax.convert import dinov2, siglip  # noqa: E402
from motionvla_jax.convert.mapping import MappingError  # noqa: E402
from motionvla_jax.convert.posemb import (  # noqa: E402
    PosEmbedShapeError,
    antialias_bicubic_matrix,
    resample_grid,
    resample_pos_embed,
)
from motionvla_jax.convert.safetensors_io import write_safetensors  # noqa: E402
from motionvla_jax.models.vision import ViTConfig, vit_from_state  # noqa: E402

TINY = dict(hidden_size=32, num_hidden_layers=3, num_attention_heads=4, image_size=28, patch_size=7)


def _randomize(model, seed):
    """Every parameter random (HF inits registers/mask to 0 and LayerScale to 1, which would hide bugs)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=gen) * 0.3)
    return model.eval()


def _save(model, path):
    model.save_pretrained(path)
    return str(path)


@pytest.fixture(scope="module")
def siglip_dir(tmp_path_factory):
    cfg = transformers.SiglipVisionConfig(intermediate_size=48, hidden_act="gelu", **TINY)
    model = _randomize(transformers.SiglipVisionModel(cfg), 0)
    return _save(model, tmp_path_factory.mktemp("siglip"))


@pytest.fixture(scope="module")
def dino_dir(tmp_path_factory):
    cfg = transformers.Dinov2WithRegistersConfig(mlp_ratio=2, num_register_tokens=4, **TINY)
    model = _randomize(transformers.Dinov2WithRegistersModel(cfg), 1)
    return _save(model, tmp_path_factory.mktemp("dino"))


def _images(n, size, seed=0):
    return np.random.default_rng(seed).integers(0, 256, size=(n, size, size, 3), dtype=np.uint8)


def _torch_pixels(images, mean, std):
    return siglip.hf_pixel_values(images, mean, std)


def _load_eager(cls, path, **kw):
    return cls.from_pretrained(path, dtype=torch.float32, attn_implementation="eager", **kw).eval()


# ---- which HF hidden_states entry is the Prismatic feature ---------------------------------------------


def test_hidden_states_index_is_second_to_last_block_without_norm(siglip_dir):
    """timm ``get_intermediate_layers(n={depth-2})`` = output of block depth-2 before the final norm;
    in transformers that is ``hidden_states[depth - 1]`` == ``hidden_states[-2]`` ([0] is the embedding)."""
    model = _load_eager(transformers.SiglipVisionModel, siglip_dir)
    pixels = _torch_pixels(_images(2, 28), (0.5,) * 3, (0.5,) * 3)
    with torch.no_grad():
        out = model(pixels, output_hidden_states=True)
        x = model.embeddings(pixels)
        for layer in model.encoder.layers[:-1]:  # every block but the last, no post_layernorm
            x = layer(x, None)
    assert len(out.hidden_states) == TINY["num_hidden_layers"] + 1
    np.testing.assert_array_equal(out.hidden_states[-2].numpy(), x.numpy())
    assert not np.allclose(out.hidden_states[-1].numpy(), out.last_hidden_state.numpy(), atol=1e-3)


# ---- SigLIP ---------------------------------------------------------------------------------------------


def test_siglip_features_match_transformers(siglip_dir):
    assert siglip.verify(siglip_dir) <= 1e-4
    cfg, state = siglip.import_hf(siglip_dir)
    assert (cfg.depth, cfg.blocks_built, cfg.num_prefix) == (3, 2, 0)
    model = _load_eager(transformers.SiglipVisionModel, siglip_dir)
    images = _images(2, 28, seed=5)
    ours = np.asarray(nnx.jit(lambda tower, x: tower(x))(vit_from_state(cfg, state), images))
    with torch.no_grad():
        hf = model(_torch_pixels(images, cfg.pixel_mean, cfg.pixel_std), output_hidden_states=True).hidden_states[-2]
    assert ours.shape == (2, 16, 32)
    np.testing.assert_allclose(ours, hf.numpy(), atol=1e-4, rtol=0)


def test_full_siglip_model_imports_its_vision_half(tmp_path):
    text = dict(vocab_size=64, hidden_size=16, intermediate_size=32, num_hidden_layers=1, num_attention_heads=2)
    vision = dict(intermediate_size=48, hidden_act="gelu_pytorch_tanh", **TINY)
    cfg = transformers.SiglipConfig(text_config=text, vision_config=vision)
    path = _save(_randomize(transformers.SiglipModel(cfg), 2), tmp_path / "full")
    with open(os.path.join(path, "config.json")) as fh:
        hf_cfg = json.load(fh)
    assert hf_cfg["model_type"] == "siglip" and detect_kind(hf_cfg) == "siglip"
    # verify() runs the transformers tower with exact GELU, which is what ours always uses.
    assert siglip.verify(path) <= 1e-4


def test_siglip_resampled_position_table(siglip_dir):
    cfg, state = siglip.import_hf(siglip_dir, image_size=42)
    hf = _load_eager(transformers.SiglipVisionModel, siglip_dir)
    table = hf.embeddings.position_embedding.weight.detach().numpy()
    expected = resample_pos_embed(table, (4, 4), (6, 6))
    assert cfg.grid == (6, 6)
    np.testing.assert_array_equal(np.asarray(state["pos_embed"][...]), expected)


# ---- DINOv2 with registers ------------------------------------------------------------------------------


def test_dino_features_match_transformers(dino_dir):
    assert dinov2.verify(dino_dir) <= 1e-4


def test_dino_import_time_resample_matches_hf_run_time_interpolation(dino_dir):
    # HF keeps the 4x4 table and interpolates per forward; ours holds the 6x6 table resampled at import.
    assert dinov2.verify(dino_dir, image_size=42) <= 1e-4


def test_dino_cls_position_row_is_folded_into_the_class_token(dino_dir):
    cfg, state = dinov2.import_hf(dino_dir)
    hf = _load_eager(transformers.Dinov2WithRegistersModel, dino_dir)
    pos = hf.embeddings.position_embeddings.detach().numpy()[0]
    cls = hf.embeddings.cls_token.detach().numpy()[0]
    np.testing.assert_allclose(np.asarray(state["cls_token"][...]), cls + pos[:1], atol=1e-7)
    np.testing.assert_array_equal(np.asarray(state["pos_embed"][...]), pos[1:])
    np.testing.assert_array_equal(
        np.asarray(state["reg_tokens"][...]), hf.embeddings.register_tokens.detach().numpy()[0]
    )
    assert (cfg.num_prefix, cfg.registers) == (5, 4)


def test_dino_hf_checkpoint_rejected_when_a_tensor_is_missing_or_extra(dino_dir, tmp_path):
    from safetensors.numpy import load_file

    tensors = load_file(os.path.join(dino_dir, "model.safetensors"))
    config = open(os.path.join(dino_dir, "config.json")).read()

    def write(name, tensors):
        out = tmp_path / name
        write_safetensors(tensors, out)
        (out / "config.json").write_text(config)
        return out

    missing = {k: v for k, v in tensors.items() if k != "encoder.layer.1.mlp.fc2.bias"}
    with pytest.raises(MappingError, match=r"missing tensor for parameter 'blocks\.1\.mlp\.fc2\.bias'"):
        dinov2.import_hf(write("missing", missing))
    extra = {**tensors, "encoder.layer.0.attention.attention.extra.weight": np.zeros((2, 2), np.float32)}
    with pytest.raises(MappingError, match="unexpected tensor 'encoder.layer.0.attention.attention.extra.weight'"):
        dinov2.import_hf(write("extra", extra))
    bad = {**tensors, "encoder.layer.0.norm1.weight": np.zeros((31,), np.float32)}
    with pytest.raises(MappingError, match=r"norm1\.weight.*shape \(31,\).*expects \(32,\)"):
        dinov2.import_hf(write("bad", bad))


# ---- configs --------------------------------------------------------------------------------------------


def test_published_configs_give_the_full_size_presets():
    so400m = {"model_type": "siglip_vision_model", "hidden_size": 1152, "intermediate_size": 4304,
              "num_hidden_layers": 27, "num_attention_heads": 16, "image_size": 224, "patch_size": 14,
              "hidden_act": "gelu_pytorch_tanh", "layer_norm_eps": 1e-6}
    assert siglip.config_from_hf(so400m) == ViTConfig.preset("siglip-so400m-14")
    dino_l = {"model_type": "dinov2_with_registers", "hidden_size": 1024, "num_hidden_layers": 24,
              "num_attention_heads": 16, "mlp_ratio": 4, "image_size": 518, "patch_size": 14,
              "num_register_tokens": 4, "layerscale_value": 1.0, "layer_norm_eps": 1e-6, "hidden_act": "gelu"}
    ours = dinov2.config_from_hf(dino_l, image_size=224)
    assert ours.replace(layer_scale_init=1e-5) == ViTConfig.preset("dinov2-l14-reg4")
    assert dinov2.config_from_hf(dino_l).grid == (37, 37)
    assert detect_kind(dino_l) == "dinov2" and detect_kind(so400m) == "siglip"


@pytest.mark.parametrize(
    "module, cfg, message",
    [
        (dinov2, {"model_type": "dinov2_with_registers", "use_swiglu_ffn": True, "hidden_size": 8}, "use_swiglu_ffn"),
        (dinov2, {"model_type": "dinov2"}, "is not dinov2_with_registers"),
        (siglip, {"model_type": "siglip_vision_model", "hidden_act": "relu"}, "is not a GELU"),
        (siglip, {"model_type": "siglip_vision_model", "hidden_size": 8}, "missing field 'num_hidden_layers'"),
    ],
)
def test_unsupported_configs_are_refused_by_name(module, cfg, message):
    with pytest.raises(ValueError, match=message):
        module.config_from_hf(cfg, source="ckpt/config.json")


# ---- position-table resampling --------------------------------------------------------------------------


def _resample_per_output_pixel(grid, out_hw):
    """Plain reference: each output pixel as a double loop over its 2-D separable weights."""
    rows = antialias_bicubic_matrix(grid.shape[0], out_hw[0])
    cols = antialias_bicubic_matrix(grid.shape[1], out_hw[1])
    out = np.zeros((*out_hw, grid.shape[2]))
    for i in range(out_hw[0]):
        for j in range(out_hw[1]):
            for y in range(grid.shape[0]):
                for x in range(grid.shape[1]):
                    out[i, j] += rows[i, y] * cols[j, x] * grid[y, x]
    return out


@pytest.mark.parametrize("in_hw, out_hw", [((37, 37), (16, 16)), ((4, 4), (6, 6)), ((5, 7), (3, 11)), ((16, 16), (16, 9))])
def test_resample_matches_torch_antialias_bicubic(in_hw, out_hw):
    grid = np.random.default_rng(0).normal(size=(*in_hw, 5))
    theirs = torch.nn.functional.interpolate(
        torch.from_numpy(grid).permute(2, 0, 1)[None], size=out_hw, mode="bicubic", antialias=True, align_corners=False
    )[0].permute(1, 2, 0).numpy()
    ours = resample_grid(grid, out_hw)
    np.testing.assert_allclose(ours, theirs, atol=1e-12, rtol=0)
    if in_hw[0] * in_hw[1] < 100:
        np.testing.assert_allclose(ours, _resample_per_output_pixel(grid, out_hw), atol=1e-12, rtol=0)
    # fp32 tables come back fp32 and within float rounding of torch's fp32 result
    theirs32 = torch.nn.functional.interpolate(
        torch.from_numpy(grid.astype(np.float32)).permute(2, 0, 1)[None], size=out_hw, mode="bicubic",
        antialias=True, align_corners=False,
    )[0].permute(1, 2, 0).numpy()
    ours32 = resample_grid(grid.astype(np.float32), out_hw)
    assert ours32.dtype == np.float32
    np.testing.assert_allclose(ours32, theirs32, atol=2e-5, rtol=0)


def test_resample_rows_are_normalized_and_shape_errors_are_clear():
    for n_in, n_out in ((37, 16), (4, 9), (7, 7)):
        np.testing.assert_allclose(antialias_bicubic_matrix(n_in, n_out).sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_array_equal(antialias_bicubic_matrix(5, 5), np.eye(5))
    with pytest.raises(PosEmbedShapeError, match=r"pos_embed: expected \[4\*4=16, C\]"):
        resample_pos_embed(np.zeros((15, 3)), (4, 4), (2, 2))


def test_imported_towers_load_into_a_vla(dino_dir, siglip_dir):
    from motionvla_jax.models.qwen2 import QwenConfig
    from motionvla_jax.models.vla import VLA, VLAConfig, load_parts

    dino = dinov2.import_hf(dino_dir, image_size=42)
    sig = siglip.import_hf(siglip_dir, image_size=42)
    cfg = VLAConfig(QwenConfig.preset("tiny"), dino[0], sig[0], action_begin=256)
    vla = nnx.eval_shape(lambda: VLA(cfg, nnx.Rngs(0)))
    load_parts(vla, dino=dino, siglip=sig)
    np.testing.assert_array_equal(np.asarray(vla.vision.dino.cls_token[...]), np.asarray(dino[1]["cls_token"][...]))
    np.testing.assert_array_equal(
        np.asarray(vla.vision.siglip.blocks.mlp.fc2.kernel[1]), np.asarray(sig[1]["blocks"]["mlp"]["fc2"]["kernel"][1])
    )
    with pytest.raises(ValueError, match="import with image_size= the model's image size"):
        load_parts(vla, dino=dinov2.import_hf(dino_dir))


def test_cli_imports_a_vision_checkpoint_at_the_model_image_size(dino_dir, tmp_path):
    import json

    from motionvla_jax.cli import main

    out = tmp_path / "dino"
    assert main(["convert", "import-hf", dino_dir, "--out", str(out), "--image-size", "42"]) == 0
    meta = json.loads((out / "model_config.json").read_text())
    assert meta["kind"] == "dinov2" and meta["config"]["image_size"] == 42
    assert main(["convert", "import-hf", dino_dir, "--out", str(tmp_path / "x"), "--action-tokens", "4"]) == 2
