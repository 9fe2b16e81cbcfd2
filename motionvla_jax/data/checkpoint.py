"""Saving and restoring the pipeline iterator with orbax, as one item of a composite checkpoint.

The iterator's state is small JSON (the data position and the skip counts), written per process as
``process_<i>-of-<n>.json`` by grain's orbax handler. The training loop puts the same two args into its own
``ocp.args.Composite`` beside the model state; these helpers are that pattern for the data item alone.
"""

from __future__ import annotations

import os

import grain
import orbax.checkpoint as ocp

DATA_ITEM = "data"


def save_args(iterator: grain.DatasetIterator) -> grain.checkpoint.CheckpointSave:
    """The orbax save arg of an iterator, for ``ocp.args.Composite(..., data=save_args(it))``."""
    return grain.checkpoint.CheckpointSave(iterator)


def restore_args(fresh_iterator: grain.DatasetIterator) -> grain.checkpoint.CheckpointRestore:
    """The orbax restore arg that sets the saved state into ``fresh_iterator`` (restored in place)."""
    return grain.checkpoint.CheckpointRestore(fresh_iterator)


def save_iterator(directory: str | os.PathLike, step: int, iterator: grain.DatasetIterator) -> None:
    """Writes ``iterator``'s state as the ``data`` item of checkpoint ``step`` under ``directory`` (waits)."""
    with ocp.CheckpointManager(os.fspath(directory)) as manager:
        manager.save(step, args=ocp.args.Composite(**{DATA_ITEM: save_args(iterator)}))
        manager.wait_until_finished()


def restore_iterator(directory: str | os.PathLike, fresh_iterator: grain.DatasetIterator,
                     step: int | None = None) -> grain.DatasetIterator:
    """Restores the ``data`` item of checkpoint ``step`` (default: the latest) into ``fresh_iterator``."""
    with ocp.CheckpointManager(os.fspath(directory)) as manager:
        step = manager.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"{directory}: no checkpoint to restore the data iterator from")
        restored = manager.restore(step, args=ocp.args.Composite(**{DATA_ITEM: restore_args(fresh_iterator)}))
    return restored[DATA_ITEM]
