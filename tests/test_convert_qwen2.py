"""Qwen2 HF import/export against transformers: logits, greedy generation, sharded files, mapping errors, CLI."""

import json
import os

import jax.numpy as jnp
import numpy as np
import pytest
import torch
import transformers

from motionvla_jax.convert import load_converted
from motionvla_jax.convert import qwen2 as cq
from motionvla_jax.convert.mapping import MappingError, flat_params
from motionvla_jax.convert.safetensors_io import INDEX_FILE, SafetensorsReader
from motionvla_jax.models.generate import generate

VOCAB = 384


def _hf_model(tied: bool, seed: int):
    torch.manual_seed(seed)
    config = transformers.Qwen2Config(
        vocab_size=VOCAB, hidden_size=64, intermediate_size=96, num_hidden_layers=2, num_attention_heads=4,
        num_key_value_heads=2, tie_word_embeddings=tied, rope_theta=1e6, rms_norm_eps=1e-6,
        attn_implementation="eager",
    )
    model = transformers.Qwen2ForCausalLM(config).eval()
    with torch.no_grad():  # HF zero-inits biases and ones-inits norms; randomize so every tensor matters
        for param in model.parameters():
            param.add_(torch.randn_like(param) * 0.1)
    return model


@pytest.fixture(scope="module", params=[True, False], ids=["tied", "untied"])
def hf_checkpoint(request, tmp_path_factory):
    model = _hf_model(request.param, seed=int(request.param))
    path = tmp_path_factory.mktemp("tied" if request.param else "untied")
    model.save_pretrained(path)
    return model, str(path)


def _tokens(seed=0, batch=3, length=10):
    rng = np.random.default_rng(seed)
    tokens = rng.integers(0, VOCAB, (batch, length)).astype(np.int32)
    valid = np.arange(length)[None] < np.array([length, 7, 3][:batch])[:, None]
    return tokens, valid


def _hf_logits(model, tokens, valid):
    with torch.no_grad():
        return model(
            input_ids=torch.from_numpy(tokens.astype(np.int64)), attention_mask=torch.from_numpy(valid.astype(np.int64))
        ).logits.numpy()


def test_import_matches_transformers_logits(hf_checkpoint):
    model, path = hf_checkpoint
    cfg, state = cq.import_hf(path)
    assert cfg.tie_embeddings == model.config.tie_word_embeddings
    assert (cfg.vocab, cfg.hidden, cfg.kv_heads, cfg.head_dim) == (VOCAB, 64, 2, 16)
    tokens, valid = _tokens()
    ours = np.asarray(cq.logits_from_tokens(cq.build_model(cfg, state), tokens, valid))
    diff = np.abs(ours - _hf_logits(model, tokens, valid))[valid]
    assert diff.max() <= 1e-4
    assert cq.verify(path) <= 1e-4


def test_greedy_generation_matches_hf_generate(hf_checkpoint):
    model, path = hf_checkpoint
    ours_model = cq.build_model(*cq.import_hf(path))
    tokens, valid = _tokens(seed=1)
    out = generate(ours_model, ours_model.embed(jnp.asarray(tokens)), jnp.asarray(valid), max_new_tokens=16)
    for row in range(tokens.shape[0]):
        prompt = torch.from_numpy(tokens[row, : valid[row].sum()].astype(np.int64))[None]
        with torch.no_grad():
            hf = model.generate(
                prompt, attention_mask=torch.ones_like(prompt), max_new_tokens=16, min_new_tokens=16,
                do_sample=False, eos_token_id=None, pad_token_id=0,
            )
        assert np.asarray(out.tokens[row]).tolist() == hf[0, prompt.shape[1] :].tolist()
    assert len(set(np.asarray(out.tokens).ravel().tolist())) > 3  # the check is not passing on a constant


def test_export_reloads_in_transformers_with_same_logits(hf_checkpoint, tmp_path):
    model, path = hf_checkpoint
    cfg, state = cq.import_hf(path)
    files = cq.export_hf(cfg, state, tmp_path / "exported", max_shard_bytes=60_000)
    assert INDEX_FILE in files  # small shards force the indexed layout
    reloaded = transformers.AutoModelForCausalLM.from_pretrained(
        tmp_path / "exported", dtype=torch.float32, attn_implementation="eager"
    ).eval()
    tokens, valid = _tokens(seed=2)
    np.testing.assert_allclose(_hf_logits(reloaded, tokens, valid), _hf_logits(model, tokens, valid), atol=1e-6)
    # and the exported files import again to the same state
    _, again = cq.import_hf(tmp_path / "exported")
    for name, value in flat_params(state).items():
        np.testing.assert_array_equal(np.asarray(flat_params(again)[name]), np.asarray(value), err_msg=name)


def test_sharded_safetensors_import(tmp_path):
    model = _hf_model(tied=False, seed=5)
    model.save_pretrained(tmp_path, max_shard_size="100KB")
    assert os.path.exists(tmp_path / INDEX_FILE)
    with SafetensorsReader(tmp_path) as reader:
        assert len({reader.file_of(k) for k in reader.keys()}) > 1
    cfg, state = cq.import_hf(tmp_path)
    tokens, valid = _tokens(seed=3)
    ours = np.asarray(cq.logits_from_tokens(cq.build_model(cfg, state), tokens, valid))
    assert np.abs(ours - _hf_logits(model, tokens, valid))[valid].max() <= 1e-4


def test_broken_index_names_the_missing_shard(tmp_path):
    model = _hf_model(tied=True, seed=8)
    model.save_pretrained(tmp_path, max_shard_size="100KB")
    index = json.loads((tmp_path / INDEX_FILE).read_text())
    victim = sorted(set(index["weight_map"].values()))[-1]
    os.remove(tmp_path / victim)
    with pytest.raises(FileNotFoundError, match=f"lives in {victim}, which is missing"):
        cq.import_hf(tmp_path)


def test_mapping_errors_name_the_tensors(tmp_path):
    from safetensors.numpy import load_file, save_file

    model = _hf_model(tied=True, seed=6)
    model.save_pretrained(tmp_path)
    tensors = load_file(tmp_path / "model.safetensors")
    del tensors["model.layers.1.mlp.up_proj.weight"]
    tensors["model.layers.0.self_attn.q_proj.bias"] = np.zeros(7, np.float32)
    tensors["model.layers.0.extra.weight"] = np.zeros(3, np.float32)
    save_file(tensors, tmp_path / "model.safetensors", metadata={"format": "pt"})
    with pytest.raises(MappingError) as err:
        cq.import_hf(tmp_path)
    message = str(err.value)
    assert "3 mapping problem(s)" in message
    assert "missing tensor for parameter 'layers.1.mlp.up_proj.kernel'" in message
    assert "unexpected tensor 'model.layers.0.extra.weight'" in message
    assert "'model.layers.0.self_attn.q_proj.bias' -> 'layers.0.attn.q_proj.bias': shape (7,)" in message


def test_config_from_hf_refuses_unsupported():
    base = json.loads(transformers.Qwen2Config(hidden_size=64, num_attention_heads=4, num_key_value_heads=2).to_json_string())
    assert cq.config_from_hf(base).rope_theta == base["rope_parameters"]["rope_theta"]
    with pytest.raises(cq.UnsupportedConfigError, match="sliding"):
        cq.config_from_hf({**base, "use_sliding_window": True})
    with pytest.raises(ValueError, match="config.json: QwenConfig.heads=4 must be a multiple of kv_heads=3"):
        cq.config_from_hf({**base, "num_key_value_heads": 3})
    with pytest.raises(cq.UnsupportedConfigError, match="not qwen2"):
        cq.config_from_hf({"model_type": "llama"})
    legacy = {k: v for k, v in base.items() if k != "rope_parameters"} | {"rope_theta": 5000.0}
    assert cq.config_from_hf(legacy).rope_theta == 5000.0


def _loop_resize(table, rows, init_ids):
    """Row by row: copy the old table, then write the mean of the untouched old rows into new/init rows."""
    keep = [r for r in range(table.shape[0]) if r not in set(init_ids)]
    mean = np.mean([table[r] for r in keep], axis=0)
    out = np.zeros((rows, table.shape[1]), table.dtype)
    for r in range(rows):
        out[r] = mean if (r in set(init_ids) or r >= table.shape[0]) else table[r]
    return out


@pytest.mark.parametrize("tied", [True, False])
def test_resize_vocab_matches_loop_reference(tied):
    model = _hf_model(tied=tied, seed=7)
    with torch.no_grad():
        params = {k: v.numpy().copy() for k, v in model.state_dict().items()}
    hf_cfg = json.loads(model.config.to_json_string())
    cfg = cq.config_from_hf(hf_cfg)
    from motionvla_jax.convert.mapping import fill_state, import_tensors, layer_params, stacked_params

    class DictReader(dict):
        def get(self, name):
            return self[name]

    abstract = cq.abstract_state(cfg)
    targets = flat_params(abstract)
    values = import_tensors(DictReader(params), cq.weight_rules(cfg), layer_params(targets, cq.STACKS),
                            source="dict", ignore=[r"lm_head\.weight"] if tied else [])
    state = fill_state(abstract, stacked_params(values, targets, cq.STACKS))
    init_ids = list(range(370, 380))
    new_cfg, new_state, report = cq.resize_vocab(cfg, state, rows=400, init_ids=init_ids)
    assert new_cfg.vocab == 400 and report.num_initialized == 10 + 16 and report.untied_head == (not tied)
    flat = flat_params(new_state)
    np.testing.assert_allclose(
        flat["embed_tokens.embedding"], _loop_resize(values["embed_tokens.embedding"], 400, init_ids), atol=1e-7
    )
    if not tied:
        np.testing.assert_allclose(
            flat["lm_head.kernel"].T, _loop_resize(values["lm_head.kernel"].T, 400, init_ids), atol=1e-7
        )
    with pytest.raises(ValueError, match="shrink"):
        cq.resize_vocab(cfg, state, rows=100, init_ids=[])


def test_cli_import_verify_export(hf_checkpoint, tmp_path, capsys):
    from motionvla_jax.cli import main

    model, path = hf_checkpoint
    out = tmp_path / "ours"
    assert main(["convert", "import-hf", path, "--out", str(out), "--action-tokens", "8",
                 "--action-begin", "370"]) == 0
    kind, config, params = load_converted(out)
    assert kind == "qwen2" and config["vocab"] == VOCAB and config["tie_embeddings"] == model.config.tie_word_embeddings
    table = params["embed_tokens"]["embedding"]
    np.testing.assert_allclose(table[370], table[377])  # both action rows hold the mean embedding
    assert main(["convert", "verify", path]) == 0
    assert "max abs diff" in capsys.readouterr().out
    assert main(["convert", "verify", path, "--tol", "0"]) == 1
    assert main(["convert", "export-hf", str(out), "--out", str(tmp_path / "hf")]) == 0
    assert main(["convert", "export-hf", str(out), "--out", str(tmp_path / "hf")]) == 2  # would mix two checkpoints
    assert main(["convert", "import-hf", str(tmp_path / "missing"), "--out", str(tmp_path / "x")]) == 2
    assert main(["convert", "import-hf", path, "--out", str(out)]) == 2  # params/ exists already


def test_stacked_layers_split_into_per_layer_names_and_back():
    import jax

    from motionvla_jax.convert.mapping import layer_params, stacked_params

    flat = {"layers.mlp.kernel": np.arange(24.0).reshape(3, 2, 4), "final_norm.scale": np.ones(4)}
    per_layer = layer_params(flat, ("layers",))
    assert sorted(per_layer) == ["final_norm.scale", "layers.0.mlp.kernel", "layers.1.mlp.kernel", "layers.2.mlp.kernel"]
    np.testing.assert_array_equal(per_layer["layers.2.mlp.kernel"], flat["layers.mlp.kernel"][2])
    shapes = layer_params({k: jax.ShapeDtypeStruct(v.shape, np.float32) for k, v in flat.items()}, ("layers",))
    assert shapes["layers.1.mlp.kernel"].shape == (2, 4)
    back = stacked_params(per_layer, flat, ("layers",))
    assert sorted(back) == sorted(flat)
    np.testing.assert_array_equal(back["layers.mlp.kernel"], flat["layers.mlp.kernel"])
