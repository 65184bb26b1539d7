"""Semantic values in [0, 1] -> RGB colours (viridis), numpy only."""

from __future__ import annotations

import numpy as np

# viridis sampled at 9 evenly spaced points (matplotlib's table), linearly interpolated.
_VIRIDIS = np.array(
    [
        [68, 1, 84],
        [71, 44, 122],
        [59, 81, 139],
        [44, 113, 142],
        [33, 144, 141],
        [39, 173, 129],
        [92, 200, 99],
        [170, 220, 50],
        [253, 231, 37],
    ],
    dtype=np.float32,
)


def viridis(values: np.ndarray) -> np.ndarray:
    """Map values (N,) in [0, 1] (clipped; NaN -> 0) to colours (N, 3) uint8."""
    v = np.nan_to_num(np.asarray(values, dtype=np.float32), nan=0.0)
    x = np.clip(v, 0.0, 1.0) * (len(_VIRIDIS) - 1)
    lo = np.minimum(np.floor(x).astype(np.int64), len(_VIRIDIS) - 2)
    frac = (x - lo)[..., None]
    rgb = _VIRIDIS[lo] * (1.0 - frac) + _VIRIDIS[lo + 1] * frac
    return np.round(rgb).astype(np.uint8)
