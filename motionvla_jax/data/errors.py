"""Errors about bad dataset content: each names the dataset, episode, step and field that was bad.

They all subclass ``DataError`` (a ``ValueError``), so the pipeline can count them as skips with one
``except DataError`` while configuration mistakes (an unknown dataset name) stay loud.
"""

from __future__ import annotations

class DataError(ValueError):
    """Bad content in one episode of one dataset."""

    def __init__(self, reason: str, *, dataset: str, episode: int | str | None = None,
                 step: int | None = None, field: str | None = None, file: str | None = None):
        self.reason = reason
        self.dataset = dataset
        self.episode = episode
        self.step = step
        self.field = field
        self.file = file
        where = [f"dataset {dataset!r}"]
        if file is not None:
            where.append(f"file {file}")
        where.append(f"episode {episode if episode is not None else '?'}")
        where.append(f"step {step if step is not None else 'all'}")
        where.append(f"field {field!r}" if field is not None else "field ?")
        super().__init__(", ".join(where) + f": {reason}")

    def __reduce__(self):
        # Keyword-only arguments need an explicit reduce to cross process boundaries (grain workers).
        kwargs = dict(dataset=self.dataset, episode=self.episode, step=self.step, field=self.field, file=self.file)
        return (_rebuild, (type(self), self.reason, kwargs))


def _rebuild(cls, reason, kwargs):
    return cls(reason, **kwargs)


class NonFiniteError(DataError):
    """A NaN or infinite value in an action or state, or one too large for arithmetic on it to stay finite."""


class CorruptRecordError(DataError):
    """A stored record that fails its checksum, is truncated or cannot be parsed (a damaged file)."""


class EmptyEpisodeError(DataError):
    """An episode with no steps (possibly after the dataset's own step dropping)."""


class MissingFieldError(DataError):
    """A feature key the dataset's standardization needs is absent, or the instruction is empty."""


class ShapeError(DataError):
    """A feature with the wrong shape or rank."""


class ImageDecodeError(DataError):
    """An image that cannot be decoded as JPEG/PNG into uint8 [H, W, 3]."""


class UnknownDatasetError(ValueError):
    """A dataset name that is not in the registry."""


class UnknownInputError(ValueError):
    """A config uses an optional model input (wrist camera, proprio state) that a dataset does not record."""


class DatasetNotFoundError(FileNotFoundError):
    """No prepared dataset at ``DATA_DIR/NAME/VERSION``."""
