"""The point arrays that callers hand to the ground filters (SMRF, CSF, ATIN)."""

from __future__ import annotations

import numpy as np

from core.errors import ParameterError


def checked_points(x, y, z) -> np.ndarray:
    """``(n, 3)`` float64 copy of the coordinates, after checking them.

    Raises
    ------
    ParameterError
        The arrays are not 1-D of one length, or a coordinate is not finite.
    """
    arrays = [np.asarray(v, dtype=np.float64) for v in (x, y, z)]
    if len({a.shape for a in arrays}) != 1 or arrays[0].ndim != 1:
        raise ParameterError(
            f"x, y and z must be 1-D arrays of equal length, got shapes "
            f"{', '.join(str(a.shape) for a in arrays)}")
    for name, a in zip("xyz", arrays):
        bad = int(np.count_nonzero(~np.isfinite(a)))
        if bad:
            raise ParameterError(
                f"{bad} point(s) have a non-finite {name}; coordinates must be finite")
    return np.column_stack(arrays)
