"""Values too large to compute with are treated like NaN/inf: the one definition every reader of actions uses.

A finite but huge value (1e308 in an npz, 3e38 from a flipped bit in a float32 record) makes squares, differences
and sums over many steps overflow, so statistics and motion labels computed from it would be silently wrong
(an episode labelled as if nothing moved). Real actions and states are far below ``MAX_ABS_VALUE`` in every
dataset; larger magnitudes are refused (or skipped and counted) with the place they were found.
"""

from __future__ import annotations

import numpy as np

# float32 squares stay finite below 1.8e19; sums of 1e6 squares below 1.8e16. 1e15 leaves room for both.
MAX_ABS_VALUE = 1e15


def first_unrepresentable(values) -> tuple[int, int, str] | None:
    """(row, column, description) of the first NaN/inf or ``|x| > MAX_ABS_VALUE`` in a [N, D] array, or None."""
    values = np.asarray(values)
    if values.dtype.kind in "iub":  # integers: only the magnitude can be too large
        bad = np.abs(values.astype(np.float64)) > MAX_ABS_VALUE
    else:
        with np.errstate(invalid="ignore"):
            bad = ~(np.abs(values) <= MAX_ABS_VALUE)  # NaN compares False, so it is caught too
    if not bad.any():
        return None
    row, column = (int(i) for i in np.argwhere(bad)[0])
    value = values[row, column]
    if np.isfinite(value):
        return row, column, (f"value {float(value):.4g} is too large to compute with (|x| > {MAX_ABS_VALUE:g}; "
                             "treated like a non-finite value)")
    return row, column, f"value {value} is not finite"
