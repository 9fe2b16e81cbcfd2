"""Wrist camera and proprio token: off = today's model exactly; on = the prefix layout, the loss arithmetic, the real
pipeline on a LIBERO-schema fixture, the policy and the server (published openpi-client), and one-line errors."""

import dataclasses
import hashlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from test_policy import DATASET, STATS, data_config, random_module

from motionvla_jax.batch import Batch
from motionvla_jax.data import augment, fixtures, pipeline, registry, sources
from motionvla_jax.data.errors import UnknownInputError
from motionvla_jax.data.normalize import normalize_actions
from motionvla_jax.data.pipeline_config import PipelineConfig
from motionvla_jax.data.sources import EpisodeSource, StandardSource, dataset_dir
from motionvla_jax.models.qwen2 import positions_from_valid
from motionvla_jax.models.vla import VLA, VLAConfig, VLAInputError, loss_fn
from motionvla_jax.policy import Policy, PolicyInputError
from motionvla_jax.tokens import QWEN

# openpi-client 0.1.2 calls websockets' sync connect() outside a context manager; websockets >= 15 warns about it.
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")
STATE_DIM = 8  # LIBERO's observation/state
ON = VLAConfig.preset("tiny", wrist_camera=True, state_dim=STATE_DIM)
STATE_STATS = {"q01": [-1.0] * 8, "q99": [1.0] * 8, "min": [-2.0] * 8, "max": [2.0] * 8}
STATS_ON = {DATASET: {**STATS[DATASET], "state": STATE_STATS}}


def _images(rng, b, size=28):
    return rng.integers(0, 256, (b, size, size, 3), dtype=np.uint8)


@pytest.fixture(scope="module")
def model_on():
    return random_module(lambda: VLA(ON, nnx.Rngs(0)), seed=1)


@pytest.fixture(scope="module")
def libero_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    fixtures.write_fixture(DATASET, root, num_episodes=2, seed=0, num_steps=(6, 8))
    return str(root)


# ---- switched off: today's model --------------------------------------------------------------------------------

def test_switched_off_the_model_equals_todays():
    """Parameters, their random initialization and the logits of the tiny preset, recorded from the code before the
    wrist camera and the state token existed (same seed, same inputs)."""
    cfg = VLAConfig.preset("tiny")
    assert cfg.num_patches == cfg.patches_per_image == 16 and cfg.prefix_layout == (("primary", 16),)
    # a config saved before the new fields existed loads as this one
    old = {k: v for k, v in cfg.to_dict().items() if k not in ("wrist_camera", "state_dim")}
    assert VLAConfig.from_dict(old) == cfg
    model = nnx.jit(lambda: VLA(cfg, nnx.Rngs(0)))()  # the same draws as eager init (one compile, not hundreds)
    flat = sorted((".".join(map(str, k)), np.asarray(v.get_value()))
                  for k, v in nnx.to_flat_state(nnx.state(model, nnx.Param)))
    assert len(flat) == 62
    digest = hashlib.sha256("\n".join(f"{k}:{v.shape}" for k, v in flat).encode()).hexdigest()
    assert digest == "c76cd83a9de6dabe631ce8a3972517f05a92f790ff56bf08c2964aae34e936e6"
    np.testing.assert_allclose(sum(np.abs(v.astype(np.float64)).sum() for _, v in flat), 3205.5580361920456,
                               rtol=1e-6)
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (2, 28, 28, 3), dtype=np.uint8)
    tokens = rng.integers(0, 256, (2, 9)).astype(np.int32)
    logits = np.asarray(_forward(model, images, tokens, np.array([9, 6], np.int32)), np.float64)
    assert logits.shape == (2, 25, 512)
    np.testing.assert_allclose(np.abs(logits).sum(), 3163.156441572998, rtol=1e-5)
    np.testing.assert_allclose(logits[0, 20, :4], [-0.13560771942138672, 0.0616120807826519, -0.19687838852405548,
                                                   -0.17257001996040344], atol=2e-5)
    np.testing.assert_allclose(logits[1, 5, 100:103], [-0.15478895604610443, -0.08763597160577774,
                                                       -0.24819131195545197], atol=2e-5)


@nnx.jit
def _forward(model, images, tokens, lengths, wrist=None, state=None):
    return model(images, tokens, lengths, wrist, state)


def test_config_validation():
    for bad in (dict(wrist_camera=1), dict(state_dim=-1), dict(state_dim=True), dict(state_dim=2.0)):
        with pytest.raises(ValueError, match="wrist_camera|state_dim"):
            VLAConfig.preset("tiny", **bad)
    assert ON.prefix_layout == (("primary", 16), ("wrist", 16), ("state", 1)) and ON.num_patches == 33
    with pytest.raises(ValueError, match="PipelineConfig.state"):
        PipelineConfig(datasets=(DATASET,), data_dir="", state="yes")
    # a proprio dimension with q01 ~= q99 that still varies is named (a constant one normalizes to 0: no warning)
    from motionvla_jax.data.stats import narrow_state_dimensions

    lines = narrow_state_dimensions({"q01": [0.0, 1.0, 0.5], "q99": [1.0, 1.0, 0.5], "min": [0.0, 1.0, 0.4],
                                     "max": [1.0, 1.0, 0.6]})
    assert len(lines) == 1 and lines[0].startswith("state dimension 2 has q01 ~= q99")


# ---- switched on: layout, masks, loss -----------------------------------------------------------------------------

@nnx.jit
def _ours_and_manual(model, images, wrist, state, tokens, lengths):
    embeds, valid = model.prefill_embeds(images, tokens, lengths, wrist, state)
    text = model.llm.embed(tokens)

    def patches(x):  # each camera alone through the towers and the projector
        return model.projector(jnp.concatenate([model.vision.dino(x), model.vision.siglip(x)], axis=-1))

    proprio = model.state_projector.fc2(jax.nn.gelu(model.state_projector.fc1(state), approximate=False))
    manual = jnp.concatenate([text[:, :1], patches(images), patches(wrist), proprio[:, None], text[:, 1:]], axis=1)
    return embeds, valid, manual


def test_prefix_is_primary_then_wrist_then_state(model_on):
    rng = np.random.default_rng(0)
    b, length = 2, 7
    images, wrist = _images(rng, b), _images(rng, b)
    state = rng.uniform(-1, 1, (b, STATE_DIM)).astype(np.float32)
    tokens = rng.integers(0, 256, (b, length)).astype(np.int32)
    lengths = np.array([7, 4], np.int32)
    embeds, valid, manual = _ours_and_manual(model_on, images, wrist, state, tokens, lengths)
    p = ON.num_patches
    assert embeds.shape == (b, p + length, ON.llm.hidden)
    np.testing.assert_allclose(np.asarray(embeds), np.asarray(manual), atol=2e-5)
    valid = np.asarray(valid)
    assert valid[:, : p + 1].all()  # token 0 and the whole prefix
    np.testing.assert_array_equal(valid[:, p + 1:], np.arange(1, length)[None] < lengths[:, None])
    # the wrist image and the state really move the primary-text logits
    base = np.asarray(_forward(model_on, images, tokens, lengths, wrist, state))
    assert not np.allclose(base, np.asarray(_forward(model_on, images, tokens, lengths, wrist[::-1], state)))
    assert not np.allclose(base, np.asarray(_forward(model_on, images, tokens, lengths, wrist, -state)))


def _batch_on(seed=0):
    rng = np.random.default_rng(seed)
    b, length = 2, 10
    tokens = rng.integers(0, 512, (b, length)).astype(np.int32)
    mask = rng.random((b, length)) < 0.6
    mask[:, 1] = True  # token 1: predicted from the last prefix entry (the state token)
    return Batch(images=_images(rng, b), tokens=tokens, lengths=np.array([10, 6], np.int32), loss_mask=mask,
                 actions=np.zeros((b, 7), np.float32), motion_codes=np.zeros((b, 6), np.int8),
                 dataset_index=np.zeros(b, np.int32), wrist_images=_images(rng, b),
                 state=rng.uniform(-1, 1, (b, STATE_DIM)).astype(np.float32))


def test_loss_equals_a_per_position_reference(model_on):
    batch = _batch_on()
    full, (loss, _), (few, few_metrics) = nnx.jit(lambda m, x: (
        m(x.images, x.tokens, x.lengths, x.wrist_images, x.state), loss_fn(m, x), loss_fn(m, x, max_targets=16)))(
        model_on, batch)
    full = np.asarray(full, np.float64)
    p = ON.num_patches
    nll = []
    for b in range(batch.batch_size):
        for t in range(1, int(batch.lengths[b])):
            if batch.loss_mask[b, t]:
                row = full[b, t + p - 1]  # text t sits at t + P; its predictor is the position before
                logp = row - np.log(np.exp(row - row.max()).sum()) - row.max()
                nll.append(-logp[batch.tokens[b, t]])
    np.testing.assert_allclose(float(loss), np.mean(nll), rtol=1e-5)
    np.testing.assert_allclose(float(few), np.mean(nll), rtol=1e-5)
    assert int(few_metrics["dropped_targets"]) == 0


def test_missing_or_unexpected_inputs_are_one_line(model_on):
    batch = _batch_on()
    args = (batch.images, batch.tokens, batch.lengths)
    cases = [((None, batch.state), "wrist_images"), ((batch.wrist_images, None), "state"),
             ((batch.wrist_images[:1], batch.state), "shape"), ((batch.wrist_images, batch.state[:, :3]), r"\[B, 8\]")]
    for (wrist, state), word in cases:
        with pytest.raises(VLAInputError, match=word) as err:
            model_on.prefill_embeds(*args, wrist, state)
        assert "\n" not in str(err.value)
    off = random_module(lambda: VLA(VLAConfig.preset("tiny"), nnx.Rngs(0)))
    with pytest.raises(VLAInputError, match="no wrist camera"):
        off.prefill_embeds(*args, batch.wrist_images)
    with pytest.raises(VLAInputError, match="no proprio token"):
        off.prefill_embeds(*args, None, batch.state)


# ---- the data pipeline ----------------------------------------------------------------------------------------------

def _real_vocab_model(seed):
    """``ON`` on the real vocabulary (151936 rows, action ids at 151665): the pipeline's and policy's token ids."""
    cfg = ON.replace(llm=ON.llm.replace(vocab=151936), action_begin=QWEN.action_begin)
    return random_module(lambda: VLA(cfg, nnx.Rngs(0)), seed=seed)


def _libero_config(data_dir, **kw):
    args = dict(datasets=(DATASET,), data_dir=data_dir, stage="finetune", image_size=28, seq_len=112, batch_size=2,
                augment=False, shuffle=False, wrist_camera=True, state=True)
    return PipelineConfig(**(args | kw))


def test_pipeline_feeds_the_wrist_image_and_the_normalized_state(libero_dir):
    built = pipeline.build_pipeline(_libero_config(libero_dir))
    batch = next(iter(built))
    stats = built.statistics[DATASET]
    assert set(stats) == {"action", "state"} and len(stats["state"]["q01"]) == STATE_DIM
    raw = EpisodeSource(dataset_dir(DATASET, libero_dir))
    for b, (_, episode, step) in enumerate(np.asarray(built.rows[:2])):
        raw_step = raw[int(episode)]["steps"][int(step)]["observation"]
        np.testing.assert_allclose(batch.state[b], normalize_actions(raw_step["state"], stats["state"]), atol=1e-6)
        expected = augment.prepare_image(augment.decode_image(raw_step["wrist_image"], 28), 28, None)
        np.testing.assert_array_equal(batch.wrist_images[b], expected)
    assert batch.wrist_images.shape == batch.images.shape and batch.state.dtype == np.float32
    # switched off, the same records hold neither (and the primary image and tokens are unchanged)
    plain = next(iter(pipeline.build_pipeline(_libero_config(libero_dir, wrist_camera=False, state=False))))
    assert plain.wrist_images is None and plain.state is None
    np.testing.assert_array_equal(plain.images, batch.images)
    np.testing.assert_array_equal(plain.tokens, batch.tokens)


def test_a_training_step_through_the_real_pipeline(libero_dir):
    from motionvla_jax.train.step import batch_sums, statistics_table

    built = pipeline.build_pipeline(_libero_config(libero_dir, augment=True, shuffle=True))
    batch = jax.tree.map(jnp.asarray, next(iter(built)))
    model = _real_vocab_model(seed=2)
    table = {k: jnp.asarray(v) for k, v in statistics_table([built.statistics[DATASET]["action"]]).items()}
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)

    @jax.jit
    def step(params, batch):
        def loss(params):
            sums = batch_sums(nnx.merge(graphdef, params, rest), batch, max_targets=48, table=table)
            return sums["nll_sum"] / sums["num_targets"], sums
        (value, sums), grads = jax.value_and_grad(loss, has_aux=True)(params)
        return value, sums, grads, jax.tree.map(lambda p, g: p - 0.05 * g, params, grads)

    value, sums, grads, updated = step(params, batch)
    assert float(sums["num_targets"]) > 0 and float(sums["dropped_targets"]) == 0 and np.isfinite(float(value))
    flat = {".".join(map(str, k)): np.asarray(v.get_value()) for k, v in nnx.to_flat_state(grads)}
    for part in ("state_projector.fc1.kernel", "state_projector.fc2.kernel"):
        assert np.abs(flat[part]).max() > 0, part
    after, _, _, _ = step(updated, batch)
    assert float(after) < float(value)
    # the wrist camera is in the loss: another wrist image, another loss
    other = dataclasses.replace(batch, wrist_images=batch.wrist_images[::-1])
    assert abs(float(step(params, other)[0]) - float(value)) > 1e-6


def test_a_dataset_without_the_input_is_one_line(libero_dir, tmp_path):
    fixtures.write_fixture("bridge_orig", tmp_path, num_episodes=1, seed=0, num_steps=(6, 6))
    with pytest.raises(UnknownInputError, match="'bridge_orig'.*wrist_image_key") as err:
        pipeline.build_pipeline(_libero_config(str(tmp_path), datasets=("bridge_orig",), state=False))
    assert "\n" not in str(err.value)
    # a registered key that the files do not hold: named with the features.json it was checked against
    spec = registry.get(DATASET)
    with pytest.MonkeyPatch.context() as mp:
        mp.setitem(registry._REGISTRY, DATASET, dataclasses.replace(spec, wrist_image_key="observation/eye_image"))
        with pytest.raises(UnknownInputError, match="features.json.*'observation/eye_image'") as err:
            StandardSource(DATASET, libero_dir, wrist=True)
    assert "\n" not in str(err.value)


# ---- policy and server ----------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def policy_on():
    return Policy(_real_vocab_model(seed=3), data_config(wrist_camera=True, state=True), STATS_ON)


def _obs(seed):
    rng = np.random.default_rng(seed)
    return (rng.integers(0, 256, (40, 52, 3), dtype=np.uint8), rng.integers(0, 256, (36, 30, 3), dtype=np.uint8),
            rng.uniform(-1.5, 1.5, STATE_DIM).astype(np.float32))


def test_policy_prepares_the_inputs_as_training_and_batches_like_single_calls(policy_on):
    meta = policy_on.metadata
    assert meta["cameras"] == ["primary", "wrist"]
    assert meta["image_keys"] == {"primary": "observation/image", "wrist": "observation/wrist_image"}
    assert meta["state"]["key"] == "observation/state" and meta["state"]["dim"] == STATE_DIM
    assert meta["prefix_layout"] == [["primary", 16], ["wrist", 16], ["state", 1]]
    image, wrist, state = _obs(0)
    np.testing.assert_allclose(policy_on.prepare_state(state), normalize_actions(state, STATE_STATS))
    singles = [policy_on.infer(*[_obs(s)[0]], "pick up the black bowl", wrist_image=_obs(s)[1], state=_obs(s)[2])
               for s in range(2)]
    batch = policy_on.infer_batch([_obs(s)[0] for s in range(2)], ["pick up the black bowl"] * 2,
                                  wrist_images=[_obs(s)[1] for s in range(2)], states=[_obs(s)[2] for s in range(2)])
    for b, single in enumerate(singles):
        np.testing.assert_array_equal(batch.action_ids[b], single.action_ids)
        assert batch.motions[b] == single.motion
    assert singles[0].action.shape == (7,)
    for kwargs, word in ((dict(state=state), "wrist_image is required"), (dict(wrist_image=wrist), "state is required"),
                         (dict(wrist_image=wrist, state=state[:5]), r"state must be a numeric \[8\]"),
                         (dict(wrist_image=wrist[..., 0], state=state), r"wrist_image must be uint8 \[H, W, 3\]")):
        with pytest.raises(PolicyInputError, match=word):
            policy_on.infer(image, "pick up the black bowl", **kwargs)
    with pytest.raises(PolicyInputError, match="wrist_camera"):  # model and data config must agree
        Policy(policy_on.model, data_config(), STATS_ON)


def test_server_round_trip_with_the_openpi_client(policy_on):
    websocket_client_policy = pytest.importorskip("openpi_client.websocket_client_policy")
    from motionvla_client.adapter import ServerPolicy
    from motionvla_jax.policy.server import ERROR_PREFIX, PolicyServer, ServerConfig

    image, wrist, state = _obs(5)
    expected = policy_on.infer(image, "put the bowl on the plate", wrist_image=wrist, state=state)
    with PolicyServer(policy_on, ServerConfig(port=0)) as server:
        client = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=server.port)
        assert client.get_server_metadata()["cameras"] == ["primary", "wrist"]
        obs = {"observation/image": image, "prompt": "put the bowl on the plate", "observation/wrist_image": wrist,
               "observation/state": state.astype(np.float64)}
        reply = client.infer(obs)
        np.testing.assert_array_equal(reply["actions"][0], expected.action)
        assert reply["motion"] == expected.motion
        for drop, key in (("observation/wrist_image", "'observation/wrist_image' is required"),
                          ("observation/state", "'observation/state' is required")):
            with pytest.raises(RuntimeError, match=key) as err:
                client.infer({k: v for k, v in obs.items() if k != drop})
            assert ERROR_PREFIX in str(err.value)
        with pytest.raises(RuntimeError, match=r"'observation/state' must be a numeric \[8\]"):
            client.infer(obs | {"observation/state": state[:7]})
        ours = ServerPolicy("127.0.0.1", server.port, connect_timeout_s=30)  # the jax-free client the evals use
        answer = ours.infer(image, "put the bowl on the plate", wrist_image=wrist, state=state)
        np.testing.assert_array_equal(answer.action, expected.action)
        ours.close()


def test_libero_client_sends_the_flipped_wrist_frame_and_the_8d_state():
    from scipy.spatial.transform import Rotation

    from motionvla_client import libero
    from motionvla_client.images import jpeg_roundtrip, rotate180

    rng = np.random.default_rng(0)
    quat = Rotation.from_rotvec([0.3, -0.2, 0.9]).as_quat()  # x, y, z, w with w > 0
    obs = {"agentview_image": rng.integers(0, 256, (32, 32, 3), dtype=np.uint8),
           "robot0_eye_in_hand_image": rng.integers(0, 256, (32, 32, 3), dtype=np.uint8),
           "robot0_eef_pos": np.array([0.1, -0.2, 1.1]), "robot0_eef_quat": quat,
           "robot0_gripper_qpos": np.array([0.03, -0.03])}
    plain = libero.policy_inputs(obs, {"cameras": ["primary"], "state": None})
    assert set(plain) == {"image"}
    both = libero.policy_inputs(obs, {"cameras": ["primary", "wrist"], "state": {"dim": 8}})
    np.testing.assert_array_equal(both["wrist_image"], jpeg_roundtrip(rotate180(obs["robot0_eye_in_hand_image"])))
    np.testing.assert_allclose(both["state"], [0.1, -0.2, 1.1, 0.3, -0.2, 0.9, 0.03, -0.03], atol=1e-6)
    assert both["state"].dtype == np.float32
    with pytest.raises(libero.EvalError, match="robot0_eye_in_hand"):
        libero.policy_inputs({k: v for k, v in obs.items() if k != "robot0_eye_in_hand_image"},
                             {"cameras": ["primary", "wrist"]})


# ---- a declared LeRobot dataset with a wrist video and a proprio key ----------------------------------------------

def test_lerobot_wrist_video_and_proprio_through_the_pipeline(tmp_path):
    av = pytest.importorskip("av")
    pa = pytest.importorskip("pyarrow")
    import json

    import pyarrow.parquet as pq
    from test_lerobot import DECLARATION, FPS, LENGTHS, NAME, write_lerobot

    from motionvla_jax.data import declared

    _, state = write_lerobot(tmp_path, np.random.default_rng(0))
    base, wrist_key = tmp_path / NAME, "observation.images.wrist"
    video_dir = base / "videos" / wrist_key / "chunk-000"
    video_dir.mkdir(parents=True)
    total = sum(LENGTHS)
    with av.open(str(video_dir / "file-000.mp4"), "w") as container:  # its own frames: 240 - 9 i (the front's 20 + 9 i)
        stream = container.add_stream("libx264", rate=FPS, options={"crf": "0", "g": "4"})
        stream.width = stream.height = 32
        stream.pix_fmt = "yuv420p"
        for i in range(total):
            container.mux(stream.encode(av.VideoFrame.from_ndarray(np.full((32, 32, 3), 240 - 9 * i, np.uint8),
                                                                   format="rgb24")))
        container.mux(stream.encode())
    episodes_file = base / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    table = pq.read_table(episodes_file)
    front = "observation.images.front"
    for part in ("chunk_index", "file_index", "from_timestamp", "to_timestamp"):
        table = table.append_column(f"videos/{wrist_key}/{part}", table.column(f"videos/{front}/{part}"))
    pq.write_table(table, episodes_file)
    info = json.loads((base / "meta" / "info.json").read_text())
    info["features"][wrist_key] = info["features"][front]
    (base / "meta" / "info.json").write_text(json.dumps(info))
    declaration = base / declared.DECLARATION_FILE
    declaration.write_text(json.dumps({**DECLARATION, "wrist_image_key": wrist_key, "proprio_key": "observation.state"}))

    episode = sources.open_dataset(NAME, tmp_path, wrist=True)[1]
    start = LENGTHS[0]
    levels = episode.wrist_images[:, 0, 0, 0].astype(int)  # yuv420 rounds by 1; neighbouring frames differ by 9
    assert np.abs(levels - (240 - 9 * (start + np.arange(LENGTHS[1])))).max() <= 2
    np.testing.assert_allclose(episode.proprio, state[start:])
    assert sources.open_dataset(NAME, tmp_path)[1].wrist_images is None  # the wrist video is decoded only when asked for
    config = PipelineConfig(datasets=(NAME,), data_dir=str(tmp_path), stage="finetune", batch_size=4, seq_len=96,
                            image_size=28, augment=False, shuffle=False, wrist_camera=True, state=True, strict=True)
    built = pipeline.build_pipeline(config, process_index=0, process_count=1)
    batch = next(iter(built))
    assert batch.wrist_images.shape == (4, 28, 28, 3) and batch.state.shape == (4, 7)
    for b, (_, ep, step) in enumerate(np.asarray(built.rows[:4])):
        row = (start if ep == 1 else 0) + int(step)
        assert abs(int(batch.wrist_images[b, 14, 14, 0]) - (240 - 9 * row)) <= 2
        np.testing.assert_allclose(batch.state[b], normalize_actions(state[row], built.statistics[NAME]["state"]),
                                   atol=1e-6)
    # a declared key the dataset does not store: one line naming the declaration's key and info.json
    declaration.write_text(json.dumps({**DECLARATION, "wrist_image_key": "observation.images.side"}))
    with pytest.raises(declared.DeclarationError, match="observation.images.side: declared as the wrist camera") as err:
        sources.open_dataset(NAME, tmp_path, wrist=True)
    assert len(str(err.value).splitlines()) == 1
    declaration.write_text(json.dumps(DECLARATION))  # no wrist key declared at all
    with pytest.raises(UnknownInputError, match=f"'{NAME}'.*add \"wrist_image_key\" to its declaration"):
        sources.open_dataset(NAME, tmp_path, wrist=True)


def test_step_flops_count_every_camera():
    """MFU must not be under-reported with the wrist camera: both images go through the vision towers."""
    from motionvla_jax.train import presets
    from motionvla_jax.train.flops import step_flops

    base = presets.get("tiny-finetune-libero_spatial")
    wrist = base.replace(model=base.model.replace(wrist_camera=True),
                         data=dataclasses.replace(base.data, wrist_camera=True))

    def vision_backward(config):  # frozen towers skip their backward pass: the difference is 2 x their forward
        return step_flops(config) - step_flops(config.replace(model=config.model.replace(freeze="vision")))

    assert vision_backward(base) > 0
    assert vision_backward(wrist) == pytest.approx(2 * vision_backward(base))


def test_motion_analysis_feeds_the_wrist_image_and_state(policy_on, libero_dir):
    from motionvla_jax.analysis import motion_eval
    from motionvla_jax.data.records import load_image

    pipe = motion_eval.held_out_pipeline(policy_on, libero_dir, "train")
    report = motion_eval.evaluate_motion(policy_on, pipe, max_samples=2, batch_size=2, progress=False, oracle=False)
    l1 = []
    for d, e, s in motion_eval._rows(pipe, 2):  # the plain reference: one call per step with every input
        episode, _ = pipe.loader.episode(int(d), int(e))
        result = policy_on.infer(np.asarray(load_image(episode, int(s), 28)), episode.instruction,
                                 wrist_image=np.asarray(load_image(episode, int(s), 28, wrist=True)),
                                 state=episode.proprio[int(s)])
        l1.append(np.abs(result.action - episode.actions[int(s)]).mean())
    assert report.samples == 2 and report.action_l1 == pytest.approx(np.mean(l1), rel=1e-5)


def test_train_config_refuses_a_model_and_data_that_disagree():
    """Before anything compiles: a model with a wrist camera / state token needs the data to feed them."""
    from motionvla_jax.train import presets
    from motionvla_jax.train.config import TrainConfigError

    base = presets.get("tiny-finetune-libero_spatial")
    for model, data in ((dict(wrist_camera=True), {}), ({}, dict(state=True)), (dict(state_dim=8), {})):
        with pytest.raises(TrainConfigError, match=r"^data.wrist_camera/data.state: the model takes") as err:
            base.replace(model=base.model.replace(**model), data=dataclasses.replace(base.data, **data))
        assert "\n" not in str(err.value)
    both = base.replace(model=base.model.replace(state_dim=8), data=dataclasses.replace(base.data, state=True))
    assert both.model.state_dim == 8


def test_serve_warm_up_passes_every_input_the_checkpoint_takes(policy_on):
    from motionvla_jax.policy.cli import warm_up

    result = warm_up(policy_on, 2)  # a policy with a wrist camera and a state refuses a call without them
    assert result.actions.shape == (2, 7)
