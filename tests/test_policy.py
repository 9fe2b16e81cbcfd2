"""Policy on a tiny random VLA with the real vocabulary: valid outputs, training-identical prompts, override, batching,
de-normalization, no recompiles, clear errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from PIL import Image

from motionvla_jax import motion
from motionvla_jax.data import fixtures, pipeline
from motionvla_jax.data.normalize import unnormalize_actions
from motionvla_jax.data.pipeline_config import PipelineConfig
from motionvla_jax.data.sources import StandardSource
from motionvla_jax.models.vla import VLA, VLAConfig
from motionvla_jax.policy import Policy, PolicyInputError
from motionvla_jax.policy.grammar import motion_texts, walk
from motionvla_jax.tokens import QWEN, ActionTokenizer

DATASET = "libero_spatial_no_noops"
STATS = {DATASET: {"action": {"q01": [-0.5, -0.4, -0.3, -0.2, -0.1, -0.05, 0.0],
                              "q99": [0.5, 0.4, 0.3, 0.2, 0.1, 0.05, 1.0],
                              "min": [-1.0] * 6 + [0.0], "max": [1.0] * 6 + [1.0],
                              "mask": [True] * 6 + [False]}}}


def random_module(build, seed=0):
    """``build()``'s module with random weights filled host-side (unit gains, zero biases, scaled normal kernels):
    eager or jitted init compiles every initializer, 10-30 s on a loaded 2-core box; this takes a fraction of one."""
    graphdef, state = nnx.split(nnx.eval_shape(build))
    rng = np.random.default_rng(seed)

    def fill(path, leaf):
        name = str(path[-2].key) if len(path) > 1 else ""
        if name in ("scale", "gamma"):
            return jnp.ones(leaf.shape, leaf.dtype)
        if name == "bias":
            return jnp.zeros(leaf.shape, leaf.dtype)
        fan_in = leaf.shape[-2] if name == "kernel" and leaf.ndim <= 3 else max(int(np.prod(leaf.shape[:-1])), 1)
        std = 1.0 if name == "embedding" else 1.0 / np.sqrt(fan_in if name == "kernel" else leaf.shape[-1])
        return jnp.asarray((std * rng.standard_normal(leaf.shape, np.float32)).astype(leaf.dtype))

    return nnx.merge(graphdef, jax.tree_util.tree_map_with_path(fill, state))


def tiny_vla(seed=0):
    """The tiny VLA on the real vocabulary (151936 rows, action ids at 151665), random weights."""
    base = VLAConfig.preset("tiny")
    cfg = base.replace(llm=base.llm.replace(vocab=151936), action_begin=QWEN.action_begin)
    return random_module(lambda: VLA(cfg, rngs=nnx.Rngs(0)), seed)


def data_config(stage="finetune", **kw):
    args = dict(datasets=(DATASET,), data_dir="", stage=stage, image_size=28, augment=False, seq_len=112)
    args.update(kw)
    return PipelineConfig(**args)


@pytest.fixture(scope="module")
def model():
    return tiny_vla()


@pytest.fixture(scope="module")
def policy(model):
    return Policy(model, data_config(), STATS)


def _image(seed, size=(40, 52)):
    return np.random.default_rng(seed).integers(0, 256, size + (3,), dtype=np.uint8)


def test_outputs_are_valid_phrases_and_denormalized_actions(policy):
    texts = set(motion_texts())
    decoder = ActionTokenizer()
    # Programs are shared by every policy of the same model graph: count what these calls add.
    before = policy.compiled_programs()
    for seed, instruction in enumerate(["pick up the black bowl", "Open the drawer", "put it on the plate"]):
        result = policy.infer(_image(seed), instruction)
        assert result.motion in texts and not result.motion_overridden
        np.testing.assert_array_equal(result.motion_code, motion.text_to_code(result.motion))
        assert result.action.dtype == np.float32 and result.action.shape == (7,)
        assert decoder.is_action(result.action_ids).all()
        normalized = decoder.decode(result.action_ids)
        np.testing.assert_array_equal(result.normalized, normalized)
        np.testing.assert_allclose(result.action, unnormalize_actions(normalized, STATS[DATASET]["action"]))
        # by hand: masked dims 0.5 (n + 1)(q99 - q01) + q01; the gripper (mask False) passes through
        lo, hi = np.array(STATS[DATASET]["action"]["q01"]), np.array(STATS[DATASET]["action"]["q99"])
        np.testing.assert_allclose(result.action[:6], (0.5 * (normalized + 1) * (hi - lo) + lo)[:6], rtol=1e-6)
        assert result.action[6] == normalized[6]
        assert set(result.timing) == {"preprocess_ms", "infer_ms", "total_ms"}
    # at most one program per prompt bucket, and the same shapes never compile again, whatever the image size
    compiled = policy.compiled_programs()
    assert compiled - before <= 3
    for seed, instruction in enumerate(["pick up the black bowl", "Open the drawer", "put it on the plate"]):
        policy.infer(_image(seed + 10), instruction)
    assert policy.compiled_programs() == compiled


def test_generated_tokens_follow_the_training_prompt(policy):
    """The prompt is exactly the training sequence's prefix, and the generated ids parse back through the grammar."""
    instruction = "pick up the black bowl"
    ids = policy.prompt_ids(instruction)
    prompt = policy.builder.build(instruction, "finetune", motion="stop", action_ids=np.full(7, QWEN.action_begin))
    np.testing.assert_array_equal(prompt.ids[: len(ids)], ids)
    override = policy.prompt_ids(instruction, "stop")
    np.testing.assert_array_equal(prompt.ids[: len(override)], override)
    assert len(prompt) - len(override) == 7 + 2  # then only the 7 action ids, <|im_end|> and "\n"
    result = policy.infer(_image(0), instruction)
    generated = (policy.builder.tokenizer.encode(result.motion, add_special_tokens=False) + [QWEN.im_end]
                 + list(policy.grammar.tail_ids) + result.action_ids.tolist())
    assert walk(policy.grammar, generated, policy.grammar.motion_start) == policy.grammar.final_state


def test_motion_override_conditions_only_the_action(policy):
    image, instruction = _image(3), "put the bowl on the plate"
    steer = "move forward down, close gripper"
    result = policy.infer(image, instruction, motion=steer)
    assert result.motion == steer and result.motion_overridden
    np.testing.assert_array_equal(result.motion_code, [1, 0, -1, 0, 0, -1])
    generated = policy.infer(image, instruction)
    again = policy.infer(image, instruction, motion=generated.motion)  # forcing the model's own text: same action
    np.testing.assert_array_equal(again.action_ids, generated.action_ids)
    for bad, match in [("move forwards", "motion: not a motion text"), ("stop ", "surrounding whitespace"),
                       (3, "motion must be a str")]:
        with pytest.raises(PolicyInputError, match=match):
            policy.infer(image, instruction, motion=bad)


def test_batch_rows_equal_single_calls_and_mix_overrides(policy):
    images = np.stack([_image(s, (28, 28)) for s in range(3)])
    instructions = ["open the drawer", "pick up the black bowl next to the plate", "stack the blocks"]
    motions = [None, "stop", None]
    batch = policy.infer_batch(images, instructions, motions)
    assert batch.actions.shape == (3, 7) and batch.motions[1] == "stop"
    assert batch.overridden.tolist() == [False, True, False] and batch.num_tokens[1] == 7
    for b in range(3):
        single = policy.infer(images[b], instructions[b], motion=motions[b])
        np.testing.assert_array_equal(batch.action_ids[b], single.action_ids)
        assert batch.motions[b] == single.motion
    compiled = policy.compiled_programs()  # one per (prompt bucket, batch size) seen so far
    policy.infer_batch(images[::-1], instructions[::-1], motions[::-1])
    for b in range(3):
        policy.infer(images[b], instructions[b], motion=motions[b])
    assert policy.compiled_programs() == compiled  # the same shapes again: nothing new to compile
    with pytest.raises(PolicyInputError, match="equally many"):
        policy.infer_batch(images, instructions[:2])
    with pytest.raises(PolicyInputError, match=r"motions\[2\]"):
        policy.infer_batch(images, instructions, [None, None, "jump"])


def test_sampling_is_seeded_and_stays_in_the_grammar(model):
    texts = set(motion_texts())
    a, b = (Policy(model, data_config(), STATS, temperature=50.0, seed=s) for s in (1, 2))  # one shared program
    first = [a.infer(_image(0), "open the drawer") for _ in range(3)]
    other = [b.infer(_image(0), "open the drawer") for _ in range(3)]
    assert all(r.motion in texts and ActionTokenizer().is_action(r.action_ids).all() for r in first + other)
    ids = lambda rs: [r.action_ids.tolist() + [r.motion] for r in rs]  # noqa: E731
    assert ids(first) != ids(other) and len({str(x) for x in ids(first)}) > 1


def test_action_only_and_pretrain_checkpoints(model):
    action_only = Policy(model, data_config("action_only"), STATS)
    result = action_only.infer(_image(1), "open the drawer")
    assert result.motion == "" and result.motion_code is None and ActionTokenizer().is_action(result.action_ids).all()
    assert action_only.metadata["generates_motion"] is False
    assert action_only.prompt_ids("open the drawer")[-3:].tolist() == action_only.builder.headers["assistant"].tolist()
    with pytest.raises(PolicyInputError, match="does not condition on motion"):
        action_only.infer(_image(1), "open the drawer", motion="stop")
    pretrain = Policy(model, data_config("pretrain"), STATS)  # stage 1: motion text only
    result = pretrain.infer(_image(1), "open the drawer")
    assert result.action is None and result.action_ids is None and result.motion in set(motion_texts())
    assert pretrain.metadata["generates_actions"] is False
    from motionvla_jax.policy.server import PolicyServer

    with pytest.raises(PolicyInputError, match="predicts no actions"):
        PolicyServer(pretrain)


def test_metadata_crop_and_input_errors(model, policy):
    assert [policy.padded_length(n) for n in (1, 16, 17, 64, 100, 112)] == [16, 16, 32, 64, 112, 112]
    meta = policy.metadata
    assert meta["image_size"] == 28 and meta["unnorm_key"] == DATASET and meta["unnorm_keys"] == [DATASET]
    assert meta["control_hz"] == 20.0 and meta["generates_motion"] and meta["center_crop"] is False
    assert meta["action"]["layout"][-1] == "gripper" and "1 = open" in meta["action"]["gripper"]
    cropped = Policy(model, data_config(augment=True), STATS)  # trained with the 0.9-area random crop
    assert cropped.center_crop and cropped.metadata["crop_scale"] == 0.9
    image = _image(5, (56, 56))
    side = 56 * np.sqrt(0.9)
    box = ((56 - side) / 2, (56 - side) / 2, (56 + side) / 2, (56 + side) / 2)
    expected = np.asarray(Image.fromarray(image).resize((28, 28), Image.Resampling.BILINEAR, box=box))
    np.testing.assert_array_equal(cropped.prepare_image(image), expected)
    plain = np.asarray(Image.fromarray(image).resize((28, 28), Image.Resampling.LANCZOS))
    np.testing.assert_array_equal(policy.prepare_image(image), plain)
    for bad, got in [(image.astype(np.float32), "float32"), (image[..., :2], "uint8")]:
        with pytest.raises(PolicyInputError, match=r"image must be uint8 \[H, W, 3\], got " + got):
            policy.infer(bad, "open the drawer")
    with pytest.raises(PolicyInputError, match="instruction: instruction is empty"):
        policy.infer(image, "  ")
    with pytest.raises(PolicyInputError, match="more than this policy's prompt_len"):
        policy.infer(image, "go " * 200)
    two = {DATASET: STATS[DATASET], "bridge_orig": STATS[DATASET]}
    with pytest.raises(PolicyInputError, match="pass one of them"):
        Policy(model, data_config(), two)
    with pytest.raises(PolicyInputError, match="'nope' is not in"):
        Policy(model, data_config(), two, unnorm_key="nope")
    assert Policy(model, data_config(), two, unnorm_key="bridge_orig").metadata["control_hz"] == 5.0


def test_prompt_matches_the_pipeline_records(policy, tmp_path):
    """Against real training batches: each row starts with the policy's override prompt of its own motion label."""
    fixtures.write_fixture(DATASET, tmp_path, num_episodes=2, seed=1, num_steps=(6, 8))
    config = data_config(data_dir=str(tmp_path), batch_size=4, shuffle=False, log_every_s=3600.0)
    batch = next(iter(pipeline.build_pipeline(config)))
    source = StandardSource(DATASET, str(tmp_path), "train")
    instructions = {source[e].instruction for e in range(len(source))}
    for row in range(4):
        tokens = batch.tokens[row, : batch.lengths[row]]
        text = motion.code_to_text(batch.motion_codes[row])
        matches = [i for i in instructions if tokens[: len(p := policy.prompt_ids(i, text))].tolist() == p.tolist()]
        assert len(matches) == 1
        rest = tokens[len(policy.prompt_ids(matches[0], text)):]
        assert ActionTokenizer().is_action(rest[:7]).all() and rest[7:].tolist() == [QWEN.im_end, 198]
        assert tokens[: len(policy.prompt_ids(matches[0]))].tolist() == policy.prompt_ids(matches[0]).tolist()
