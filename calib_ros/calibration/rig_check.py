"""Sanity checks of a solved stereo rig: swapped cameras, implausible sizes.

A left/right stereo rig (REP 103/104 optical frames: x right, y down, z forward) has
the right camera's centre on the +x side of the left camera. With the convention of
:class:`~calib_ros.core.results.StereoCalibration`, x_right = R x_left + T, the right
camera's centre in the left frame is c = -R^T T (the camera centre of eq. (1),
docs/METHODS.md section 1);
for a correct rig c_x > 0 and the right rectified projection has P[0,3] = -f B < 0.
When the topics or image folders of the two cameras are exchanged, c_x < 0 and
stereo_image_proc would see negative disparities: :func:`check_rig` refuses that
unless told the inputs were swapped on purpose.

Size checks only warn, with the numbers: a baseline over ``max_baseline_m`` or a
square side over ``max_square_m`` (typically a square given in millimetres where
metres are expected) is implausible for a lab rig.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from calib_ros.core.errors import RefusedError

#: Largest plausible baseline of a lab stereo rig, m.
MAX_BASELINE_M = 5.0
#: Largest plausible board square, m (a square "12" meant in mm is 12 m here).
MAX_SQUARE_M = 0.5
#: The baseline counts as horizontal when |c_x| is at least this fraction of |c|.
_HORIZONTAL = 0.5


@dataclass(frozen=True, slots=True)
class RigCheck:
    """What :func:`rig_findings` found.

    Attributes:
        right_centre_m: (3,) right camera centre in the left optical frame, m.
        swapped: the right camera sits on the -x side of the left one (horizontal rig).
        warnings: one sentence per implausible size, with the numbers.
    """

    right_centre_m: NDArray[np.float64]
    swapped: bool
    warnings: tuple[str, ...]


def rig_findings(R: NDArray[np.float64], T: NDArray[np.float64], *, square_m: float | None,
                 max_baseline_m: float = MAX_BASELINE_M,
                 max_square_m: float = MAX_SQUARE_M) -> RigCheck:
    """Check a rig's extrinsics (and the board square it was solved with).

    Args:
        R: (3, 3) rotation, x_right = R x_left + T.
        T: (3,) translation, m.
        square_m: the board square side used, m (None: not checked).
        max_baseline_m: warn above this baseline, m.
        max_square_m: warn above this square side, m.

    Returns:
        The findings; never raises.
    """
    R = np.asarray(R, float).reshape(3, 3)
    T = np.asarray(T, float).reshape(3)
    c = -R.T @ T
    norm = float(np.linalg.norm(c))
    swapped = norm > 0 and c[0] < 0 and abs(c[0]) >= _HORIZONTAL * norm
    warnings: list[str] = []
    if norm > max_baseline_m:
        warnings.append(f"baseline {norm:.3f} m is implausible for a lab rig (> "
                        f"{max_baseline_m:g} m); check the square size unit (metres)")
    if square_m is not None and square_m > max_square_m:
        warnings.append(f"board square {square_m:g} m is implausible (> {max_square_m:g} m): "
                        f"was it given in millimetres? {square_m:g} mm is "
                        f"{square_m / 1000:g} m")
    return RigCheck(c, bool(swapped), tuple(warnings))


def check_rig(R: NDArray[np.float64], T: NDArray[np.float64], *, square_m: float | None,
              swap_remedy: str, max_baseline_m: float = MAX_BASELINE_M) -> tuple[str, ...]:
    """Refuse a swapped rig; return the size warnings.

    Args:
        R: (3, 3) rig rotation, x_right = R x_left + T.
        T: (3,) rig translation, m.
        square_m: board square side, m (None: not checked).
        swap_remedy: how the caller's user exchanges the inputs (e.g. ``"pass --swap"``).
        max_baseline_m: warn above this baseline, m.

    Returns:
        The warnings of :func:`rig_findings` (may be empty).

    Raises:
        RefusedError: the right camera is on the left (-x) side of the left camera.
    """
    found = rig_findings(R, T, square_m=square_m, max_baseline_m=max_baseline_m)
    if found.swapped:
        c = found.right_centre_m
        raise RefusedError(
            f"left and right cameras look swapped: the right camera centre is at x = "
            f"{c[0]:+.4f} m in the left camera frame (a left/right rig has it at +x; "
            f"stereo_image_proc would see negative disparities); exchange the left and "
            f"right inputs (swap the topics or image globs) or {swap_remedy}")
    return found.warnings


__all__ = ["MAX_BASELINE_M", "MAX_SQUARE_M", "RigCheck", "check_rig", "rig_findings"]
