"""Covariance from an information matrix, refusing what the observations do not determine."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from calib_ros.core.errors import DegenerateGeometryError

FloatArray = NDArray[np.float64]

#: Smallest eigenvalue of an information matrix, relative to its largest, that still
#: determines the parameters (below it the inverse is numerical noise, and may not even be
#: positive definite).
MIN_RELATIVE_EIGENVALUE = 1e-12


def covariance_from_information(H: FloatArray, scale: float = 1.0, *,
                                what: str = "the parameters") -> FloatArray:
    """Return ``H^-1 * scale`` for a symmetric positive-definite information matrix ``H``.

    Args:
        H: (n, n) information matrix, e.g. J^T J of a least-squares fit (per unit noise
            variance).
        scale: the noise variance it is scaled by.
        what: what the fit estimates, for the error message.

    Returns:
        (n, n) covariance.

    Raises:
        DegenerateGeometryError: ``H`` is not finite or not positive definite to working
            precision (its smallest eigenvalue at most :data:`MIN_RELATIVE_EIGENVALUE`
            times its largest): the observations do not determine ``what``.
    """
    H = np.asarray(H, float)
    if not determined(H):
        raise DegenerateGeometryError(f"the observations do not determine {what}")
    return np.asarray(np.linalg.inv(H) * scale, dtype=float)


def determined(H: FloatArray) -> NDArray[np.bool_]:
    """Which of a stack of information matrices determine their parameters.

    The test of :func:`covariance_from_information`, one answer per matrix.

    Args:
        H: (..., n, n) symmetric information matrices.

    Returns:
        (...) True where ``H`` is finite and positive definite to working precision.
    """
    H = np.asarray(H, float)
    finite = np.asarray(np.isfinite(H).all(axis=(-2, -1)))
    w = np.linalg.eigvalsh(np.where(finite[..., None, None], H, 0.0))
    return finite & (w[..., 0] > MIN_RELATIVE_EIGENVALUE * w[..., -1]) & (w[..., -1] > 0)


__all__ = ["MIN_RELATIVE_EIGENVALUE", "covariance_from_information", "determined"]
