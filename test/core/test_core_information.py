"""covariance_from_information: the inverse where the data determine the parameters, a
clear refusal (not a non-positive-definite "covariance") where they do not."""

from __future__ import annotations

import numpy as np
import pytest

from calib_ros.core.errors import DegenerateGeometryError
from calib_ros.core.information import covariance_from_information


def test_positive_definite_information_gives_the_scaled_inverse() -> None:
    rng = np.random.default_rng(0)
    J = rng.normal(size=(20, 6)) * [1e3, 1e3, 1e3, 10, 10, 10]  # mixed units, px/m, px/rad
    H = J.T @ J
    C = covariance_from_information(H, 0.04)
    np.testing.assert_allclose(C @ H, 0.04 * np.eye(6), atol=1e-12)
    assert np.all(np.linalg.eigvalsh(C) > 0)


@pytest.mark.parametrize("case", ["singular", "near-singular", "nan", "zero"])
def test_undetermined_parameters_are_refused_by_name(case: str) -> None:
    rng = np.random.default_rng(1)
    J = rng.normal(size=(8, 6))
    if case in ("singular", "near-singular"):
        J[:, 5] = J[:, 4] * 2.0 + (1e-10 * rng.normal(size=8) if case == "near-singular" else 0)
    H = J.T @ J
    if case == "nan":
        H[0, 0] = np.nan
    if case == "zero":
        H = np.zeros((6, 6))
    with pytest.raises(DegenerateGeometryError, match="do not determine the pose"):
        covariance_from_information(H, 1.0, what="the pose")


def test_determined_answers_per_matrix_of_a_stack() -> None:
    from calib_ros.core.information import determined

    rng = np.random.default_rng(2)
    J = rng.normal(size=(4, 10, 7))
    J[1, :, 6] = J[1, :, 5]  # rank-deficient
    H = np.einsum("bki,bkj->bij", J, J)
    H[2, 0, 0] = np.inf
    assert determined(H).tolist() == [True, False, False, True]
    assert bool(determined(H[0])) and not bool(determined(H[1]))
