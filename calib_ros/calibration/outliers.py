"""Robust outlier rejection of the calibration bundle (METHODS.md eq. 12.1).

A corner is an outlier when its residual exceeds ``outlier_sigma`` times the largest of
the global robust scale (1.4826 MAD), its view's and its board point's own scales, each
capped at :data:`LOCAL_SCALE_CAP` times the global one: real views differ in noise and
real boards are not flat, so one global scale would cut good corners of a noisy view or
a biased board point, while a gross error still stands out.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, TypeVar

import numpy as np
from numpy.typing import NDArray

from calib_ros.calibration.bundle import BundleResult

if TYPE_CHECKING:
    from calib_ros.calibration.calibrate import CalibrationOptions

FloatArray = NDArray[np.float64]
_Scalar = TypeVar("_Scalar", bound=np.generic)


def _robust_sigma(residuals: FloatArray) -> float:
    """1.4826 * MAD of residual coordinates (px): a standard deviation robust to outliers."""
    r = np.asarray(residuals).ravel()
    return float(1.4826 * np.median(np.abs(r - np.median(r)))) if len(r) else 0.0


def _split(values: NDArray[_Scalar], lengths: Sequence[int]) -> list[NDArray[_Scalar]]:
    """Split ``values`` along its first axis into consecutive runs of ``lengths`` rows.

    Args:
        values: (sum(lengths), ...) array.
        lengths: row count of each run.

    Returns:
        One array per entry of ``lengths`` (empty list when ``lengths`` is).
    """
    return np.split(values, np.cumsum(lengths)[:-1]) if lengths else []


#: A view's or a board point's own residual scale counts up to this many times the
#: global one (METHODS.md eq. 12.1): a group noisier than that is itself suspect.
LOCAL_SCALE_CAP = 3.0


#: Groups (views, board points) with fewer corners than this keep the global scale.
MIN_GROUP_CORNERS = 4


def _group_medians(values: FloatArray, group: NDArray[np.intp],
                   counts: NDArray[np.intp]) -> FloatArray:
    """Median of ``values`` within each group, as :func:`numpy.median` gives it.

    Args:
        values: (V,) values.
        group: (V,) group index 0..G-1 of each value.
        counts: (G,) number of values per group (all > 0).

    Returns:
        (G,) medians.
    """
    ordered = values[np.lexsort((values, group))]
    starts = np.concatenate(([0], np.cumsum(counts)[:-1]))
    return 0.5 * (ordered[starts + (counts - 1) // 2] + ordered[starts + counts // 2])


def _group_scales(residuals: FloatArray, groups: NDArray[np.int64]) -> FloatArray:
    """Per row, :func:`_robust_sigma` of the rows sharing its group (0 in small groups).

    Vectorized (two sorts instead of one median pair per group): the same values as
    ``_robust_sigma`` applied group by group.
    """
    if not len(groups):
        return np.zeros(0)
    rows = np.asarray(residuals, float).reshape(len(groups), -1)
    per_row = rows.shape[1]
    _, inverse, row_counts = np.unique(groups, return_inverse=True, return_counts=True)
    group = np.repeat(inverse.ravel(), per_row)
    counts = row_counts * per_row
    values = rows.ravel()
    med = _group_medians(values, group, counts)
    mad = _group_medians(np.abs(values - med[group]), group, counts)
    scale = np.where(row_counts >= MIN_GROUP_CORNERS, 1.4826 * mad, 0.0)
    return scale[inverse.ravel()]


def corner_scales(residuals: FloatArray, lengths: Sequence[int],
                  point_ids: NDArray[np.int64]) -> FloatArray:
    """Robust residual scale of each corner (METHODS.md eq. 12.1).

    Real corners are heteroscedastic: blur, distance and contrast change the noise from
    view to view, and a board that is not flat biases the same board point in every view.
    The scale of a corner is the largest of the global robust scale (1.4826 MAD), its
    view's and its board point's, capped at ``LOCAL_SCALE_CAP`` global scales.

    Args:
        residuals: (M, 2) residuals (px), views concatenated in order.
        lengths: corners per view (they sum to M).
        point_ids: (M,) board point id of each residual row.

    Returns:
        (M,) scales (px).
    """
    r = np.asarray(residuals, float).reshape(-1, 2)
    g = _robust_sigma(r)
    views = np.repeat(np.arange(len(lengths)), lengths)
    s = np.maximum(g, np.maximum(_group_scales(r, views),
                                 _group_scales(r, np.asarray(point_ids, np.int64))))
    return np.minimum(s, LOCAL_SCALE_CAP * g)


def inlier_masks(residuals: Sequence[FloatArray], point_ids: Sequence[NDArray[np.integer]],
                 options: CalibrationOptions) -> list[NDArray[np.bool_]]:
    """The robust mode's outlier rule (METHODS.md eq. 12.1): per view, the corners kept.

    A corner is an outlier when its residual exceeds ``options.outlier_sigma`` times its
    :func:`corner_scales` scale and ``options.outlier_floor_px``; a non-finite residual
    always is.

    Args:
        residuals: per view, (N_v, 2) residuals (px) of one camera.
        point_ids: per view, (N_v,) board point ids of those residuals.
        options: ``outlier_sigma`` and ``outlier_floor_px``.

    Returns:
        Per view, (N_v,) True for the inliers.
    """
    lengths = [len(r) for r in residuals]
    if not sum(lengths):
        return [np.ones(0, bool) for _ in lengths]
    r = np.concatenate([np.asarray(v, float).reshape(-1, 2) for v in residuals])
    r = np.where(np.isfinite(r), r, 1e6)  # non-finite: the farthest of outliers
    ids = np.concatenate([np.asarray(i, np.int64) for i in point_ids])
    thr = np.maximum(options.outlier_sigma * corner_scales(r, lengths, ids),
                     options.outlier_floor_px)
    return _split(np.linalg.norm(r, axis=1) <= thr, lengths)


def _outlier_masks(bundle: BundleResult, camera: int, lengths: Sequence[int],
                   point_ids: NDArray[np.int64],
                   options: CalibrationOptions) -> list[NDArray[np.bool_]]:
    """Per view, the corners of ``camera`` within the outlier threshold (eq. 12.1)."""
    return inlier_masks(_split(bundle.residuals[camera], lengths), _split(point_ids, lengths),
                        options)


def _has_outliers(fit: BundleResult, lengths: Sequence[int], point_ids: NDArray[np.int64],
                  options: CalibrationOptions) -> bool:
    """Any residual of camera 0 beyond the outlier threshold (then the robust pass runs)."""
    return not all(m.all() for m in _outlier_masks(fit, 0, lengths, point_ids, options))


def _merge_mask(first: NDArray[np.bool_], second: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """Combine a mask over all points with a mask over the points the first kept."""
    out = first.copy()
    out[np.flatnonzero(first)] = second
    return out


__all__ = ["LOCAL_SCALE_CAP", "MIN_GROUP_CORNERS", "corner_scales", "inlier_masks"]
