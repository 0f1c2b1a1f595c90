"""Central-difference Jacobians for tests."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


def central_jacobian(
    fn: Callable[[np.ndarray], np.ndarray], x: np.ndarray, eps: float = 1e-6
) -> np.ndarray:
    """d fn / d x at x by central differences: (len(fn(x)), len(x))."""
    x = np.asarray(x, dtype=np.float64)
    f0 = np.asarray(fn(x)).ravel()
    J = np.zeros((f0.size, x.size))
    for i in range(x.size):
        dx = np.zeros_like(x)
        dx.flat[i] = eps
        J[:, i] = (np.asarray(fn(x + dx)).ravel() - np.asarray(fn(x - dx)).ravel()) / (2 * eps)
    return J
