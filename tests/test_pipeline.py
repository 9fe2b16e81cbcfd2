"""The grain pipeline end to end on every registered dataset's fixture: labels, masks, images, resume, shards."""

import numpy as np
import pytest
import orbax.checkpoint as ocp

from motionvla_jax import motion
from motionvla_jax.data import augment, checkpoint, fixtures, pipeline, registry, sharding
from motionvla_jax.data.normalize import normalize_actions
from motionvla_jax.data.sources import StandardSource
from motionvla_jax.data.stats import dataset_statistics
from motionvla_jax.parallel.mesh import make_mesh
from motionvla_jax.tokens import QWEN, ActionTokenizer, load_qwen_tokenizer


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("fixtures")
    for name in registry.names():
        fixtures.write_fixture(name, root, num_episodes=2, seed=3, num_steps=(6, 9))
    return str(root)


def _config(data_dir, datasets, **kw):
    args = dict(datasets=tuple(datasets), data_dir=data_dir, stage="finetune", batch_size=4, seq_len=96,
                augment=False, log_every_s=3600.0)
    args.update(kw)
    return pipeline.PipelineConfig(**args)


def _take(iterator, n):
    return [next(iterator) for _ in range(n)]


def _assert_batches_equal(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        for field in ("images", "tokens", "lengths", "loss_mask", "actions", "motion_codes", "dataset_index"):
            np.testing.assert_array_equal(getattr(x, field), getattr(y, field), err_msg=field)


class Reference:
    """What a record must hold, computed straight from the package's parts (source, labeler, stats, tokenizer)."""

    def __init__(self, data_dir, name):
        self.source = StandardSource(name, data_dir, "train")
        self.fps = registry.get(name).fps
        episodes = [self.source[e] for e in range(len(self.source))]
        # The registry says which signal each dataset is labelled from: its realized path (with the physical-unit
        # state defaults) or, like Bridge, its actions.
        on_path = registry.get(name).motion_signal == "states" and episodes[0].states is not None
        signals = [motion.state_signal(ep.states[:, :3], ep.actions, ep.states[:, 3:6]) if on_path else ep.actions
                   for ep in episodes]
        self.config = motion.default_config("states" if on_path else "actions")
        self.q01, self.q99 = np.quantile(np.concatenate(signals).astype(np.float64), [0.01, 0.99], axis=0)
        self.codes = [motion.label(s, self.fps, self.q01, self.q99, config=self.config) for s in signals]
        self.episodes = episodes
        self.stats = dataset_statistics(name, data_dir)["action"]

    def targets(self, stage, episode, step):
        """Token ids the loss mask must select, in order, from the tokenizer directly."""
        tokenizer = load_qwen_tokenizer()
        out = []
        if stage != "action_only":
            text = motion.code_to_text(self.codes[episode][step])
            out += tokenizer.encode(text, add_special_tokens=False) + [QWEN.im_end]
        if stage != "pretrain":
            action = normalize_actions(self.episodes[episode].actions[step], self.stats)
            out += ActionTokenizer().encode(action).tolist() + [QWEN.im_end]
        return out


def _check_rows(pipe, batches, references, stage, check_images=True):
    """Every row of ``batches`` against the reference of the (dataset, episode, step) the pipeline read there."""
    positions = 0
    tokenizer = load_qwen_tokenizer()
    for batch in batches:
        assert batch.images.shape == (pipe.config.batch_size, 224, 224, 3) and batch.images.dtype == np.uint8
        assert batch.tokens.shape == (pipe.config.batch_size, pipe.config.seq_len) and batch.tokens.dtype == np.int32
        for row in range(batch.batch_size):
            d, e, t = (int(v) for v in pipe.rows[positions])
            positions += 1
            ref = references[pipe.plans[d].name]
            assert batch.dataset_index[row] == d
            np.testing.assert_array_equal(batch.motion_codes[row], ref.codes[e][t])
            np.testing.assert_allclose(batch.actions[row], normalize_actions(ref.episodes[e].actions[t], ref.stats))
            n = batch.lengths[row]
            assert batch.tokens[row, n:].tolist() == [QWEN.pad] * (pipe.config.seq_len - n)
            assert not batch.loss_mask[row, n:].any()
            assert batch.tokens[row][batch.loss_mask[row]].tolist() == ref.targets(stage, e, t)
            text = tokenizer.decode(batch.tokens[row, :n].tolist())
            assert ref.episodes[e].instruction.strip().lower() in text
            if check_images:
                image = augment.decode_image(ref.episodes[e].images[t], size=224)
                np.testing.assert_array_equal(batch.images[row], augment.prepare_image(image, 224, None))


def test_every_registered_dataset_goes_through_the_pipeline(data_dir):
    names = registry.names()
    pipe = pipeline.build_pipeline(_config(data_dir, names, batch_size=8))
    assert pipe.datasets == names and pipe.skips.total() == 0
    sizes = np.array([len(p.index) for p in pipe.plans])
    np.testing.assert_allclose(pipe.probabilities, sizes / sizes.sum())  # balanced by size at equal weights
    batches = _take(iter(pipe), 8)
    seen = np.concatenate([b.dataset_index for b in batches])
    assert set(seen.tolist()) == set(range(len(names)))  # every dataset reaches a batch
    references = {name: Reference(data_dir, name) for name in names}
    _check_rows(pipe, batches, references, "finetune")


@pytest.mark.parametrize("stage", ["pretrain", "action_only"])
def test_loss_masks_select_exactly_the_stage_targets(data_dir, stage):
    names = ("bridge_orig", "viola")
    pipe = pipeline.build_pipeline(_config(data_dir, names, stage=stage))
    references = {name: Reference(data_dir, name) for name in names}
    _check_rows(pipe, _take(iter(pipe), 3), references, stage, check_images=False)


def test_augmentation_is_deterministic_per_record_and_off_for_eval(data_dir):
    names = ("taco_play",)
    a = _take(iter(pipeline.build_pipeline(_config(data_dir, names, augment=True))), 2)
    b = _take(iter(pipeline.build_pipeline(_config(data_dir, names, augment=True))), 2)
    _assert_batches_equal(a, b)
    plain = _take(iter(pipeline.build_pipeline(_config(data_dir, names, augment=False))), 2)
    np.testing.assert_array_equal(a[0].tokens, plain[0].tokens)  # same records, only the images differ
    assert not np.array_equal(a[0].images, plain[0].images)
    other = _take(iter(pipeline.build_pipeline(_config(data_dir, names, augment=True, seed=5))), 2)
    assert not np.array_equal(a[0].images, other[0].images)


def test_shuffle_is_global_and_reshuffles_each_epoch(data_dir):
    pipe = pipeline.build_pipeline(_config(data_dir, ("jaco_play",), batch_size=1))
    n = len(pipe.plans[0].index)
    epoch0 = [tuple(pipe.rows[i][1:]) for i in range(n)]
    epoch1 = [tuple(pipe.rows[i][1:]) for i in range(n, 2 * n)]
    assert sorted(epoch0) == sorted(epoch1) == sorted(map(tuple, pipe.plans[0].index.rows.tolist()))
    assert epoch0 != epoch1 and epoch0 != sorted(epoch0)
    unshuffled = pipeline.build_pipeline(_config(data_dir, ("jaco_play",), batch_size=1, shuffle=False))
    assert [tuple(unshuffled.rows[i][1:]) for i in range(n)] == sorted(epoch0)


def test_resume_from_state_and_from_orbax_gives_the_same_batches(data_dir, tmp_path):
    config = _config(data_dir, ("bridge_orig", "libero_goal_no_noops"), augment=True)
    it = iter(pipeline.build_pipeline(config))
    _take(it, 3)
    state = it.get_state()
    with ocp.CheckpointManager(tmp_path / "ckpt") as manager:  # the data item as train.checkpoint writes it
        manager.save(3, args=ocp.args.Composite(**{checkpoint.DATA_ITEM: checkpoint.save_args(it)}))
        manager.wait_until_finished()
    expected = _take(it, 3)

    fresh = iter(pipeline.build_pipeline(config))
    fresh.set_state(state)
    _assert_batches_equal(_take(fresh, 3), expected)

    with ocp.CheckpointManager(tmp_path / "ckpt") as manager:
        restored = manager.restore(3, args=ocp.args.Composite(**{checkpoint.DATA_ITEM: checkpoint.restore_args(
            iter(pipeline.build_pipeline(config)))}))[checkpoint.DATA_ITEM]
    _assert_batches_equal(_take(restored, 3), expected)


def test_process_shards_are_disjoint_cover_and_form_a_global_batch(data_dir):
    names = ("stanford_hydra_dataset_converted_externally_to_rlds", "berkeley_autolab_ur5")
    whole = pipeline.build_pipeline(_config(data_dir, names, batch_size=8, augment=True))
    halves = [pipeline.build_pipeline(_config(data_dir, names, augment=True), process_index=i, process_count=2)
              for i in range(2)]
    for i, half in enumerate(halves):
        assert [tuple(half.rows[k]) for k in range(20)] == [tuple(whole.rows[2 * k + i]) for k in range(20)]
    first = next(iter(whole))
    parts = [next(iter(h)) for h in halves]
    for field in ("images", "tokens", "motion_codes", "actions"):
        np.testing.assert_array_equal(getattr(parts[0], field), getattr(first, field)[0::2])
        np.testing.assert_array_equal(getattr(parts[1], field), getattr(first, field)[1::2])
    global_batch = sharding.to_global(first, make_mesh((4, 2), ("data", "model")))
    assert global_batch.tokens.shape == (8, 96) and global_batch.tokens.sharding.spec[0] == "data"
    np.testing.assert_array_equal(np.asarray(global_batch.images), first.images)


def test_a_worker_process_gives_the_same_records_and_resumes(data_dir):
    names = ("austin_sailor_dataset_converted_externally_to_rlds",)
    config = _config(data_dir, names, batch_size=2, augment=True)
    expected = _take(iter(pipeline.build_pipeline(config)), 4)
    # Records are a function of their position alone, so a worker computes exactly what this process would.
    it = iter(pipeline.build_pipeline(dataclass_replace(config, num_workers=1)))
    try:
        _assert_batches_equal(_take(it, 2), expected[:2])
        state = it.get_state()
    finally:
        it.close()
    fresh = iter(pipeline.build_pipeline(dataclass_replace(config, num_workers=1)))
    try:
        fresh.set_state(state)
        _assert_batches_equal(_take(fresh, 2), expected[2:])
    finally:
        fresh.close()


def dataclass_replace(config, **kw):
    import dataclasses

    return dataclasses.replace(config, **kw)


def test_config_is_validated_with_clear_messages(data_dir):
    with pytest.raises(ValueError, match="stage"):
        _config(data_dir, ("viola",), stage="warmup")
    with pytest.raises(ValueError, match="weights"):
        _config(data_dir, ("viola", "taco_play"), weights=(1.0,))
    with pytest.raises(ValueError, match="datasets"):
        _config(data_dir, ())
    with pytest.raises(ValueError, match="motion_config"):
        _config(data_dir, ("viola",), motion_method="fixed", motion_config=motion.AdaptiveConfig())
    with pytest.raises(ValueError, match="twice"):
        _config(data_dir, ("viola", "viola"))
