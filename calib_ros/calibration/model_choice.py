"""``--model auto``: the lens model chosen from the data (METHODS.md 9.4).

1. **Field of view.** The equidistant model (eq. 1f) fits a normal lens as well as a
   fisheye and needs no guess, so it is fitted first; its rays give the half field across
   the image width (the angle to the axis of the rays of the left and right edge pixels on
   the principal point's row) and the largest angle of any detected corner. A pinhole model
   (plumb_bob, rational_polynomial: r = f tan(theta) before distortion) cannot image 90
   degrees and needs ever stronger distortion terms towards it; beyond
   :data:`PINHOLE_MAX_HALF_FIELD_DEG` across the width, or with a corner beyond
   :data:`PINHOLE_MAX_CORNER_DEG`, ``equidistant`` is chosen without comparison.
2. **Held-out error.** Otherwise plumb_bob (k3 held at 0, as ``--model plumb_bob``) and
   rational_polynomial are fitted too (every candidate with the final solve's settings:
   ``--fix``, ``--free-skew``, ``--equal-focal``), and each of the three is k-fold cross-validated
   (:func:`calib_ros.calibration.crossval.cross_validate_mono`, held-out corners with each
   held-out pose refitted, METHODS.md eq. 9.1). The simplest model, in the order
   plumb_bob (4 distortion terms), equidistant (4), rational_polynomial (8), whose held-out
   RMS is within :data:`PARSIMONY` of the best is chosen: a model with more terms must
   predict unseen views clearly better to be preferred.

Stereo rigs get one model for both cameras: the field test takes the wider camera, the
held-out RMS pools both cameras' corners. Fewer views than a 2-fold split needs: the field
test alone (plumb_bob for a narrow lens).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from functools import partial
from typing import Any

import numpy as np

from calib_ros.calibration.calibrate import CalibrationOptions, QualityGate, calibrate_mono
from calib_ros.calibration.crossval import DEFAULT_FOLDS, cross_validate_mono, max_folds
from calib_ros.core.camera import CameraModel, ParameterMask
from calib_ros.core.errors import CalibError
from calib_ros.core.observations import Detection
from calib_ros.core.results import MonoCalibration
from calib_ros.core.targets import Target

#: The value of ``model`` that asks for the choice.
AUTO = "auto"
#: Models in the order of preference (fewest distortion terms first).
CANDIDATES = ("plumb_bob", "equidistant", "rational_polynomial")
#: Half field across the image width (deg) beyond which only equidistant is considered.
PINHOLE_MAX_HALF_FIELD_DEG = 60.0
#: A detected corner this far off the axis (deg) rules the pinhole models out.
PINHOLE_MAX_CORNER_DEG = 80.0
#: A model is chosen over a simpler one only when its held-out RMS is below PARSIMONY x
#: the simpler one's: the simplest within 1 / PARSIMONY of the best wins.
PARSIMONY = 0.95


@dataclass(frozen=True, slots=True)
class ModelChoice:
    """The model ``auto`` chose and why.

    Attributes:
        model: the chosen REP 104 name.
        reason: one sentence saying why.
        half_field_deg: the larger angle to the optical axis (deg) of the rays of the
            image's left and right edge pixels on the principal point's row, from the
            equidistant fit (the wider camera of a rig); twice it is the field across the
            width when the principal point is centred.
        max_corner_deg: largest angle of a detected corner to the optical axis (deg).
        held_out_px: k-fold held-out reprojection RMS (px) of every model compared (empty
            when the field decided); NaN for a model whose fit failed.
        folds: k of the comparison (0 when the field decided).
    """

    model: str
    reason: str
    half_field_deg: float
    max_corner_deg: float
    held_out_px: dict[str, float] = field(default_factory=dict)
    folds: int = 0

    def to_json(self) -> dict[str, Any]:
        """Return the choice as a JSON-ready dict (``model_choice`` of ``--json``)."""
        return {"model": self.model, "reason": self.reason,
                "half_field_deg": self.half_field_deg, "max_corner_deg": self.max_corner_deg,
                "held_out_px": dict(self.held_out_px), "folds": self.folds}


#: How a candidate model's fit is set up: model name -> the final solve's options for it.
OptionsFor = Callable[[str], CalibrationOptions]


def candidate_options(model: str, *, robust: bool = True) -> CalibrationOptions:
    """The default options of a candidate, the quality gate off.

    ``--model MODEL``'s mask: k3 held at 0 for plumb_bob, every term of the others free.

    Args:
        model: a REP 104 model name.
        robust: robust fit (as the final solve).
    """
    fix = ("k3",) if model == "plumb_bob" else ()
    return CalibrationOptions(model=model, mask=ParameterMask(fix_distortion=fix),
                              robust=robust, gate=QualityGate(enabled=False))


def _candidate(options_for: OptionsFor, model: str) -> CalibrationOptions:
    """A candidate's options: the final solve's for that model, the quality gate off."""
    return replace(options_for(model), gate=QualityGate(enabled=False))


def _angles_deg(camera: CameraModel, uv: np.ndarray) -> np.ndarray:
    """Angles (deg) of the rays of pixels ``uv`` to the optical axis (NaN where undefined)."""
    rays = camera.unproject(np.asarray(uv, float).reshape(-1, 2))
    norm = np.linalg.norm(rays, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.degrees(np.arccos(np.clip(rays[:, 2] / norm, -1.0, 1.0)))


def field_of(camera: CameraModel, detections: Sequence[Detection]) -> tuple[float, float]:
    """(larger angle of the left/right edge rays, largest corner angle) to the axis, deg.

    Args:
        camera: the camera (an equidistant fit: it images beyond 90 degrees).
        detections: its views.
    """
    w = camera.image_size[0]
    edges = _angles_deg(camera, np.array([[0.0, camera.cy], [w - 1.0, camera.cy]]))
    corners = _angles_deg(camera, np.concatenate([d.image_points for d in detections]))
    half = float(np.nanmax(edges)) if np.isfinite(edges).any() else float("nan")
    top = float(np.nanmax(corners)) if np.isfinite(corners).any() else float("nan")
    return half, top


def _held_out(cameras: Sequence[Sequence[Detection]], target: Target, model: str,
              folds: int, options_for: OptionsFor,
              fits: Sequence[MonoCalibration] | None = None) -> float:
    """Pooled k-fold held-out RMS (px) of ``model`` over the cameras' views; NaN on failure.

    ``fits``: the model's fits of all views of each camera, when already made.
    """
    options = _candidate(options_for, model)
    sq, n = 0.0, 0
    for i, dets in enumerate(cameras):
        try:
            full = fits[i] if fits is not None else calibrate_mono(dets, target,
                                                                   options=options)
            cv = cross_validate_mono(dets, target, full, options=options, folds=folds,
                                     halves=False)
        except CalibError:
            return float("nan")
        m = sum(len(d) for d in dets)
        sq += cv.reprojection_px ** 2 * m
        n += m
    return float(np.sqrt(sq / n)) if n and np.isfinite(sq) else float("nan")


def choose_model(cameras: Sequence[Sequence[Detection]], target: Target, *,
                 robust: bool = True, folds: int = DEFAULT_FOLDS,
                 options_for: OptionsFor | None = None) -> ModelChoice:
    """Choose plumb_bob, rational_polynomial or equidistant for the views of a camera or rig.

    Args:
        cameras: per camera (one, or left and right), its detections.
        target: the planar target.
        robust: robust fits (as the final solve), when ``options_for`` is not given.
        folds: k of the held-out comparison (fewer when there are few views).
        options_for: the final solve's options for a model (the user's held coefficients,
            skew and focal settings; a held coefficient a model lacks is ignored, as in the
            final solve); every candidate is fitted with them, the quality gate off.
            Default: :func:`candidate_options`.

    Returns:
        The choice with its figures.

    Raises:
        NotEnoughViewsError, SolverError: the equidistant fit failed (no calibration is
            possible from these views).
    """
    if options_for is None:
        options_for = partial(candidate_options, robust=robust)
    fisheye = [calibrate_mono(d, target, options=_candidate(options_for, "equidistant"))
               for d in cameras]
    fields = [field_of(f.camera, d) for f, d in zip(fisheye, cameras, strict=True)]
    # the wider camera; a NaN (edge rays the fit cannot invert) must not hide the other's
    # field (Python's max keeps a leading NaN)
    half = max((f[0] for f in fields if np.isfinite(f[0])), default=float("nan"))
    top = max((f[1] for f in fields if np.isfinite(f[1])), default=float("nan"))
    if half > PINHOLE_MAX_HALF_FIELD_DEG or top > PINHOLE_MAX_CORNER_DEG:
        return ModelChoice("equidistant", (
            f"fisheye: the image's left/right edge {half:.0f} deg off the axis, corners up to "
            f"{top:.0f} deg (a pinhole model stops short of 90 deg; equidistant beyond "
            f"{PINHOLE_MAX_HALF_FIELD_DEG:.0f} deg)"), half, top)
    n = min(len(d) for d in cameras)
    k = max_folds(n, folds)
    if k < 2:
        return ModelChoice("plumb_bob", (
            f"the image's left/right edge {half:.0f} deg off the axis: a pinhole lens; {n} "
            "views are too few to "
            "compare the models out of sample"), half, top)
    held = {m: _held_out(cameras, target, m, k, options_for,
                         fisheye if m == "equidistant" else None) for m in CANDIDATES}
    finite = [v for v in held.values() if np.isfinite(v)]
    if not finite:
        return ModelChoice("plumb_bob", (
            f"the image's edge {half:.0f} deg off the axis; no model could be cross-validated"),
            half, top, held, k)
    best = min(finite)
    chosen = next(m for m in CANDIDATES if np.isfinite(held[m]) and PARSIMONY * held[m] <= best)
    figures = ", ".join(f"{m} {v:.4f}" for m, v in held.items())
    return ModelChoice(chosen, (
        f"the image's left/right edge {half:.0f} deg off the axis; {k}-fold held-out RMS "
        f"(px): {figures}; "
        f"{chosen}: the fewest terms within {100 * (1 / PARSIMONY - 1):.0f} % of the best"),
        half, top, held, k)


__all__ = ["AUTO", "CANDIDATES", "ModelChoice", "OptionsFor", "candidate_options",
           "choose_model", "field_of"]
