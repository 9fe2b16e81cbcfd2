"""Reading RLDS datasets (array_record / TFRecord, no TensorFlow), per-dataset standardization, statistics.

Light to import: tfds, PIL and array_record are imported inside the functions that need them.
"""

from motionvla_jax.data.episode import StandardEpisode, decode_image
from motionvla_jax.data.errors import (DataError, DatasetNotFoundError, EmptyEpisodeError, ImageDecodeError,
                                       MissingFieldError, NonFiniteError, ShapeError, UnknownDatasetError)
from motionvla_jax.data.registry import DatasetSpec, get, names

__all__ = ["StandardEpisode", "decode_image", "DataError", "DatasetNotFoundError", "EmptyEpisodeError",
           "ImageDecodeError", "MissingFieldError", "NonFiniteError", "ShapeError", "UnknownDatasetError",
           "DatasetSpec", "get", "names"]
