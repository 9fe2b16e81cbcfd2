"""Saving and restoring the pipeline iterator with orbax, as one item of a composite checkpoint.

The iterator's state is small JSON (the data position and the skip counts), written per process as
``process_<i>-of-<n>.json`` by grain's orbax handler. The training loop puts the same two args into its own
``ocp.args.Composite`` beside the model state (``train.checkpoint.save`` / ``restore``).
"""

from __future__ import annotations

import grain

DATA_ITEM = "data"


def save_args(iterator: grain.DatasetIterator) -> grain.checkpoint.CheckpointSave:
    """The orbax save arg of an iterator, for ``ocp.args.Composite(..., data=save_args(it))``."""
    return grain.checkpoint.CheckpointSave(iterator)


def restore_args(fresh_iterator: grain.DatasetIterator) -> grain.checkpoint.CheckpointRestore:
    """The orbax restore arg that sets the saved state into ``fresh_iterator`` (restored in place)."""
    return grain.checkpoint.CheckpointRestore(fresh_iterator)
