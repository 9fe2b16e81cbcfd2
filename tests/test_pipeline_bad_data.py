"""Bad data: each class is skipped and counted per dataset and reason (batches stay full), or raised in strict mode."""

import copy
import logging
from collections.abc import Sequence

import numpy as np
import pytest

from motionvla_jax.data import errors, fixtures, pipeline
from motionvla_jax.data.sources import StandardSource

NAME = "libero_spatial_no_noops"


class CorruptedSource(Sequence):
    """A real fixture source whose raw episodes are damaged before the registry's standardization runs."""

    def __init__(self, data_dir):
        self.inner = StandardSource(NAME, data_dir, "train")

    def __len__(self):
        return len(self.inner)

    def __getitem__(self, episode):
        raw = self.inner.raw[episode]
        steps = [copy.deepcopy(dict(step)) for step in raw["steps"]]
        if episode == 0:
            steps[2]["observation"]["image"] = b"\xff\xd8 this is no jpeg"
        elif episode == 1:
            steps[2]["action"] = np.array([0, 0, 0, 0, np.nan, 0, 0], np.float32)
        elif episode == 2:
            steps = []
        elif episode == 3:
            for step in steps:
                step["language_instruction"] = b""
        elif episode == 4:
            steps[1]["action"] = np.array([0, 0, np.inf, 0, 0, 0, 0], np.float32)
        return self.inner.spec.standardize({**raw, "steps": steps}, episode=episode)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("bad")
    fixtures.write_fixture(NAME, root, num_episodes=7, seed=11, num_steps=(6, 8))
    return str(root)


def _config(data_dir, **kw):
    args = dict(datasets=(NAME, "no_such_dataset"), data_dir=data_dir, stage="finetune", batch_size=3, seq_len=96,
                augment=False, num_epochs=1, log_every_s=3600.0)
    args.update(kw)
    return pipeline.PipelineConfig(**args)


def test_bad_data_is_skipped_counted_and_logged(data_dir, caplog):
    source = CorruptedSource(data_dir)
    with caplog.at_level(logging.INFO, logger="motionvla_jax.data.skips"):
        pipe = pipeline.build_pipeline(_config(data_dir), sources={NAME: source})
        assert pipe.datasets == (NAME,)
        assert pipe.skips.counts() == {(NAME, "empty_episode"): 1, (NAME, "missing_instruction"): 1,
                                       (NAME, "non_finite"): 2, ("no_such_dataset", "unknown_dataset"): 1}
        np.testing.assert_array_equal(pipe.plans[0].index.episode_lengths[1:5], [0, 0, 0, 0])
        good_steps = len(pipe.plans[0].index)
        it = iter(pipe)
        batches = list(it)
    # One epoch of the good episodes minus the undecodable step, in full batches only.
    assert len(batches) == (good_steps - 1) // 3
    assert all(b.tokens.shape == (3, 96) and b.images.shape == (3, 224, 224, 3) for b in batches)
    assert it.skips.get(NAME, "undecodable_image") == 1
    assert it.skips.get(NAME, "non_finite") == 2  # the index-time counts are part of the iterator's counter
    assert "libero_spatial_no_noops: non_finite=2" in caplog.text
    assert "no_such_dataset: unknown_dataset=1" in caplog.text
    assert "undecodable_image=1" in caplog.text  # logged when the epoch ends


def test_skip_counts_survive_a_restore(data_dir):
    config = _config(data_dir, num_epochs=None, shuffle=False)
    it = iter(pipeline.build_pipeline(config, sources={NAME: CorruptedSource(data_dir)}))
    for _ in range(4):  # past episode 0 step 2 (unshuffled)
        next(it)
    assert it.skips.get(NAME, "undecodable_image") == 1
    state = it.get_state()
    expected = [next(it) for _ in range(2)]
    fresh = iter(pipeline.build_pipeline(config, sources={NAME: CorruptedSource(data_dir)}))
    fresh.set_state(state)
    assert fresh.skips.counts() == {**it.skips.counts()}
    got = [next(fresh) for _ in range(2)]
    for a, b in zip(got, expected):
        np.testing.assert_array_equal(a.tokens, b.tokens)
        np.testing.assert_array_equal(a.images, b.images)


def test_strict_mode_raises_with_dataset_episode_step_and_field(data_dir):
    with pytest.raises(errors.UnknownDatasetError, match="no_such_dataset"):
        pipeline.build_pipeline(_config(data_dir, strict=True), sources={NAME: CorruptedSource(data_dir)})
    with pytest.raises(errors.NonFiniteError,
                       match=rf"dataset '{NAME}', episode 1, step 2, field 'action'"):
        pipeline.build_pipeline(_config(data_dir, datasets=(NAME,), strict=True),
                                sources={NAME: CorruptedSource(data_dir)})


class OnlyImageBroken(CorruptedSource):
    """Only the undecodable image: the damage that indexing cannot see and loading must catch."""

    def __getitem__(self, episode):
        if episode == 0:
            return super().__getitem__(episode)
        return self.inner[episode]


def test_strict_mode_raises_on_an_undecodable_image_at_load_time(data_dir):
    config = _config(data_dir, datasets=(NAME,), strict=True, shuffle=False)
    it = iter(pipeline.build_pipeline(config, sources={NAME: OnlyImageBroken(data_dir)}))
    with pytest.raises(errors.ImageDecodeError, match=rf"dataset '{NAME}', episode 0, step 2, field 'image'"):
        next(it)


def test_a_prompt_longer_than_seq_len_is_skipped_or_raised(data_dir):
    config = _config(data_dir, datasets=(NAME,), seq_len=40, shuffle=False, num_epochs=None)
    with pytest.raises(ValueError, match=r"1000 records in a row had a prompt longer than seq_len: .*field 'tokens': "
                                         r"the prompt needs \d+ tokens, seq_len is 40; raise seq_len"):
        next(iter(pipeline.build_pipeline(config, sources={NAME: OnlyImageBroken(data_dir)})))
    strict = _config(data_dir, datasets=(NAME,), seq_len=40, strict=True, shuffle=False)
    with pytest.raises(errors.DataError, match=r"episode 0, step 0, field 'tokens'.*seq_len is 40"):
        next(iter(pipeline.build_pipeline(strict, sources={NAME: OnlyImageBroken(data_dir)})))


def test_a_dataset_with_no_usable_steps_is_an_error(data_dir):
    class AllEmpty(CorruptedSource):
        def __getitem__(self, episode):
            raise errors.EmptyEpisodeError("episode has no steps", dataset=NAME, episode=episode, field="steps")

    with pytest.raises(ValueError, match="no usable steps"):
        pipeline.build_pipeline(_config(data_dir, datasets=(NAME,)), sources={NAME: AllEmpty(data_dir)})
