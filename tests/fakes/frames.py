"""Row-vector transforms for (N, 3) arrays.

``x @ M`` with a 3×3 M goes through BLAS at a poor shape and is several times slower than
einsum for millions of rays; every frame change in the tracer uses this instead.
"""
from __future__ import annotations

import numpy as np


def rows_times(x: np.ndarray, M: np.ndarray) -> np.ndarray:
    """x @ M for x of shape (..., 3)."""
    return np.einsum("...j,jk->...k", x, M)
