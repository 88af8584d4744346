"""The calibration pipeline as one library call: bag, image folders or saved session in,
a :class:`CalibrationRun` out.

``calib-ros calibrate``, the examples and Python users (notebooks, lab pipelines) all call
:func:`calibrate_bag`, :func:`calibrate_images` or :func:`resolve_session`, then
:func:`write_run` for the files. No argparse and no ROS here: options are typed keyword
arguments, and every error is a :class:`~calib_ros.core.errors.CalibError` whose message
names the keyword argument to change.

The solver (scipy) is imported while the bag's detection workers run (``prepare``), so
its import costs no wall time on the bag path.
"""

from __future__ import annotations

import glob
import importlib
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from calib_ros import __version__
from calib_ros.calibration.detection import DetectorOptions
from calib_ros.calibration.gate import QualityGate
from calib_ros.calibration.views import (
    DEFAULT_LEFT_TOPIC,
    DEFAULT_RIGHT_TOPIC,
    CollectedViews,
    OfflineOptions,
    collect_from_images,
    collect_views,
)
from calib_ros.core.camera import ParameterMask, distortion_names
from calib_ros.core.errors import InputError, QualityGateError
from calib_ros.core.results import MonoCalibration, StereoCalibration
from calib_ros.core.rotation import rotation_angle, rotvec_to_matrix
from calib_ros.core.targets import Target

if TYPE_CHECKING:
    from calib_ros.calibration.calibrate import CalibrationOptions

Calibration = StereoCalibration | MonoCalibration
ProgressCallback = Callable[[dict[str, float]], None]


@dataclass(frozen=True, slots=True, kw_only=True)
class SolveSettings:
    """How to solve (the same for every input).

    Attributes:
        model: ``plumb_bob``, ``rational_polynomial`` or ``equidistant`` (fisheye), the
            REP 104 names.
        fix: distortion coefficients held at 0 (None: ``k3`` for plumb_bob, none for the
            others).
        free_skew: estimate the skew (default held at 0).
        equal_focal: estimate one focal length fx = fy.
        robust: outlier rejection (soft-L1 pass, views and corners dropped).
        gate: quality gate thresholds; ``QualityGate(enabled=False)`` keeps every result.
        max_views: views kept for the solve (a well-spread subset).
        rect_half_fov_deg: equidistant stereo: half field of view kept across the width of
            the rectified images (P focal = (w/2) / tan(rect_half_fov_deg)).
        folds: k of the k-fold cross-validation (None: 5 from 10 views on, else off;
            0: off).
        cross_validation: compute the out-of-sample figures (cross-validation, halves);
            None: for image files and sessions, and for bags only when ``folds`` is given
            (on a long recording the k re-solves would cost more than the whole rest).
    """

    model: str = "plumb_bob"
    fix: tuple[str, ...] | None = None
    free_skew: bool = False
    equal_focal: bool = False
    robust: bool = True
    gate: QualityGate = field(default_factory=QualityGate)
    max_views: int = 60
    rect_half_fov_deg: float = 65.0
    folds: int | None = None
    cross_validation: bool | None = None

    def options(self) -> CalibrationOptions:
        """The engine's options (imports the solver)."""
        from calib_ros.calibration.calibrate import CalibrationOptions

        fix = self.fix if self.fix is not None else (
            ("k3",) if self.model == "plumb_bob" else ())
        return CalibrationOptions(model=self.model, mask=ParameterMask(
            fix_skew=not self.free_skew, equal_focal=self.equal_focal,
            fix_distortion=tuple(fix)), robust=self.robust, gate=self.gate,
            rect_half_fov_deg=self.rect_half_fov_deg)

    def detector(self, *, stills: bool) -> DetectorOptions:
        """The detector for this lens model: image files (``stills``) get the thorough
        search, streams the coarse-to-fine one; fisheye lenses the sector-based detector
        (:func:`~calib_ros.calibration.fisheye.fisheye_detector`)."""
        options = DetectorOptions(thorough=True) if stills else DetectorOptions(
            coarse_scale=0.5)
        if self.model == "equidistant":
            from calib_ros.calibration.fisheye import fisheye_detector
            return fisheye_detector(options)
        return options


@dataclass(frozen=True, slots=True, kw_only=True)
class CalibrationRun:
    """One run of the pipeline.

    Attributes:
        result: the calibration (stereo, or one camera). When ``refused`` is set it failed
            the quality gate: inspect it, do not use it.
        views: the views the solve used (``views.stats`` counts what was read, detected,
            kept and dropped, per reason).
        target: the calibration target.
        source: where the views came from (JSON-able).
        measures: what the quality gate measured.
        refused: the gate's refusal (reasons with remedies), None when accepted.
        truth_errors: errors against a synthetic bag's truth.yaml (``compare_truth``).
        timing_s: ``detect``, ``solve`` (and ``total``) wall times.
        settings: the solve settings used.
        advice: coverage advice with remedies (never a refusal), e.g. "cover the left edge".
        cross_validation: out-of-sample figures (``folds``, ``reprojection_px``,
            ``epipolar_px``, ``halves``), None when off or too few views.
        image_paths: image inputs: the (left, right) files of every input pair, indexed
            by the views' ``stamp_ns``; None for bags and sessions.
        warnings: what looks implausible but is not refused (e.g. a baseline of 8 m, a
            square given in millimetres).
    """

    result: Calibration
    views: CollectedViews
    target: Target
    source: dict[str, Any]
    measures: dict[str, Any]
    refused: QualityGateError | None
    truth_errors: dict[str, Any] | None
    timing_s: dict[str, float]
    settings: SolveSettings
    advice: tuple[str, ...] = ()
    cross_validation: dict[str, Any] | None = None
    image_paths: tuple[tuple[Path, Path | None], ...] | None = None
    warnings: tuple[str, ...] = ()

    @property
    def accepted(self) -> bool:
        """The quality gate accepted the result (or was disabled)."""
        return self.refused is None

    @property
    def stereo(self) -> bool:
        return isinstance(self.result, StereoCalibration)


# --------------------------------------------------------------------------- inputs


def truth_path_of(bag: Path) -> Path | None:
    """The truth.yaml in or beside a bag, if any (synthetic bags carry one)."""
    cand = bag / "truth.yaml" if bag.is_dir() else bag.parent / "truth.yaml"
    return cand if cand.exists() else None


def _load_truth(bag: Path | None, board: Target | None,
                compare_truth: bool) -> dict[str, Any] | None:
    """The truth mapping when it is used: for the board when none is given, or to compare."""
    path = truth_path_of(bag) if bag is not None else None
    if compare_truth and path is None:
        raise InputError("`compare_truth` needs a truth.yaml in or beside the bag")
    if path is None or not (compare_truth or board is None):
        return None
    # A synthetic bag's truth.yaml holds every frame's corners (MBs): read once, when used.
    from calib_ros.io.truth import load_yaml_mapping
    return load_yaml_mapping(path)


def _board(board: Target | None, truth: Mapping[str, Any] | None) -> Target:
    if board is not None:
        return board
    if truth is not None and truth.get("board") is not None:
        from calib_ros.core.targets import target_from_description
        return target_from_description(truth["board"])
    raise InputError("no calibration target given: pass `board` = make_target('chessboard', "
                     "cols, rows, square) (cols x rows count inner corners, square in metres)")


def _paths(images: str | Sequence[str | Path]) -> list[Path]:
    if isinstance(images, str):
        return [Path(p) for p in sorted(glob.glob(images))]
    return [Path(p) for p in images]


def _import_solver() -> None:
    importlib.import_module("calib_ros.calibration.calibrate")


def _warm(prepare: Callable[[], object] | None) -> None:
    """Import what the solve needs (and what ``prepare`` imports) ahead of time."""
    _import_solver()
    if prepare is not None:
        prepare()


# --------------------------------------------------------------------------- pipelines


@dataclass(frozen=True, slots=True, kw_only=True)
class CollectedInput:
    """Views gathered from an input, before the solve.

    Attributes:
        views: the selected views and the counts of what was read, kept and dropped.
        target: the calibration target.
        source: where the views came from (JSON-able).
        truth: the bag's truth.yaml mapping, when it was asked for (``compare_truth``).
        elapsed_s: wall time spent gathering.
        image_paths: image inputs: the (left, right) files of every input pair, indexed by
            the views' ``stamp_ns`` (image files get their index as stamp).
    """

    views: CollectedViews
    target: Target
    source: dict[str, Any]
    truth: Mapping[str, Any] | None = None
    elapsed_s: float = 0.0
    image_paths: tuple[tuple[Path, Path | None], ...] | None = None


def collect_bag(bag: str | Path, *, board: Target | None = None,
                left_topic: str = DEFAULT_LEFT_TOPIC,
                right_topic: str | None = DEFAULT_RIGHT_TOPIC, slop_s: float | None = None,
                max_views: int = 60, workers: int | None = None, skip: bool = True,
                compare_truth: bool = False, progress: ProgressCallback | None = None,
                prepare: Callable[[], object] | None = None,
                detector: DetectorOptions | None = None) -> CollectedInput:
    """Read a bag and select its views (arguments as for :func:`calibrate_bag`;
    ``detector``: None for :meth:`SolveSettings.detector` of the default model)."""
    t0 = time.perf_counter()
    path = Path(bag)
    truth = _load_truth(path, board, compare_truth)
    target = _board(board, truth)
    opts = OfflineOptions(
        left_topic=left_topic, right_topic=right_topic,
        slop_ns=None if slop_s is None else int(slop_s * 1e9),
        detector=detector or SolveSettings().detector(stills=False), workers=workers,
        skip_similar=skip,
        skip_moving=skip, min_interval_s=OfflineOptions().min_interval_s if skip else 0.0,
        max_views=max_views)

    views = collect_views(path, target, options=opts, progress=progress,
                          prepare=lambda: _warm(prepare))
    return CollectedInput(views=views, target=target,
                          source={"bag": str(path), "left_topic": left_topic,
                                  "right_topic": right_topic},
                          truth=truth if compare_truth else None,
                          elapsed_s=time.perf_counter() - t0)


def collect_images(left: str | Sequence[str | Path],
                   right: str | Sequence[str | Path] | None = None, *, board: Target,
                   max_views: int = 60, detector: DetectorOptions | None = None,
                   prepare: Callable[[], object] | None = None,
                   progress: Callable[[int, int], None] | None = None) -> CollectedInput:
    """Detect the board in image files and select the views (arguments as for
    :func:`calibrate_images`; ``detector``: None for :meth:`SolveSettings.detector` of the
    default model; ``prepare``: called in a thread while the images are decoded;
    ``progress(done, total)``: called as image pairs are detected)."""
    t0 = time.perf_counter()
    left_paths = _paths(left)
    right_paths = _paths(right) if right is not None else None
    # Decoding and detection release the GIL: the solver (scipy) is imported meanwhile.
    warm = threading.Thread(target=_warm, args=(prepare,), daemon=True)
    warm.start()
    try:
        views = collect_from_images(left_paths, right_paths, board,
                                    detector=detector or SolveSettings().detector(stills=True),
                                    max_views=max_views, progress=progress)
    finally:
        warm.join()
    source: dict[str, Any] = {"left_images": left if isinstance(left, str) else
                              [str(p) for p in left_paths]}
    if right is not None:
        source["right_images"] = right if isinstance(right, str) else [
            str(p) for p in right_paths or []]
    paths = tuple(zip(left_paths, right_paths if right_paths is not None
                      else [None] * len(left_paths), strict=True))
    return CollectedInput(views=views, target=board, source=source,
                          elapsed_s=time.perf_counter() - t0, image_paths=paths)


def collect_session(session: str | Path, *, board: Target | None = None,
                    truth_of: str | Path | None = None, max_views: int = 60) -> CollectedInput:
    """The views of a saved session file (arguments as for :func:`resolve_session`);
    ``truth_of``: a bag whose truth.yaml the result is compared with; at most
    ``max_views`` well-spread views are kept, chosen as for a bag (the solve's cost grows
    with the views)."""
    from calib_ros.io.session import load_session

    t0 = time.perf_counter()
    truth = _load_truth(Path(truth_of), None, True) if truth_of is not None else None
    loaded = load_session(session, expect_target=board)
    pairs = tuple(loaded.pairs)
    if len(pairs) > max_views:
        from calib_ros.calibration.selection import ViewSelector

        stereo = loaded.image_size_right is not None
        selector = ViewSelector(loaded.target, stereo=stereo, max_views=max_views, stills=True)
        for left, right in pairs:
            selector.offer(left, right if stereo else None)
        pairs = tuple(selector.views(selector.select(max_views)))
    views = CollectedViews(pairs, dict(loaded.stats), loaded.image_size_left,
                           loaded.image_size_right, 0.0, 0, None, len(pairs))
    return CollectedInput(views=views, target=loaded.target, source=dict(loaded.source),
                          truth=truth, elapsed_s=time.perf_counter() - t0)


def calibrate_bag(bag: str | Path, *, board: Target | None = None,
                  left_topic: str = DEFAULT_LEFT_TOPIC,
                  right_topic: str | None = DEFAULT_RIGHT_TOPIC,
                  slop_s: float | None = None, settings: SolveSettings | None = None,
                  workers: int | None = None, skip: bool = True,
                  compare_truth: bool = False, progress: ProgressCallback | None = None,
                  prepare: Callable[[], object] | None = None) -> CalibrationRun:
    """Calibrate a stereo rig (or, with ``right_topic=None``, one camera) from a bag.

    Args:
        bag: rosbag2 folder (MCAP or sqlite3) or bare ``.mcap``.
        board: the target; None takes it from the bag's truth.yaml (synthetic bags).
        left_topic, right_topic: image topics (right None: mono calibration of left_topic).
        slop_s: stereo pairing tolerance (None: half a frame interval).
        settings: model, fixed coefficients, robustness, gate, views kept.
        workers: detection processes (None: one per core).
        skip: skip frames that cannot add a view (similar, moving, within the interval);
            False runs the detector on every pair.
        compare_truth: fill ``truth_errors`` from the bag's truth.yaml.
        progress: running counts after each bag segment (see
            :func:`~calib_ros.calibration.views.collect_views`).
        prepare: called while the detection workers run (e.g. to import a report library).

    Returns:
        The run; ``run.refused`` tells whether the quality gate refused it.

    Raises:
        InputError, BagError: bad input (message names the argument to change).
        NotEnoughViewsError, DegenerateGeometryError, SolverError: no calibration possible.
    """
    settings = settings or SolveSettings()
    collected = collect_bag(bag, board=board, left_topic=left_topic, right_topic=right_topic,
                            slop_s=slop_s, max_views=settings.max_views, workers=workers,
                            skip=skip, compare_truth=compare_truth, progress=progress,
                            prepare=prepare, detector=settings.detector(stills=False))
    return solve(collected, settings)


def calibrate_images(left: str | Sequence[str | Path],
                     right: str | Sequence[str | Path] | None = None, *,
                     board: Target, settings: SolveSettings | None = None) -> CalibrationRun:
    """Calibrate from image files: stereo when ``right`` is given (paired by sorted name).

    Args:
        left, right: a glob pattern or a list of image paths per camera.
        board: the target.
        settings: model, fixed coefficients, robustness, gate, views kept.

    Raises:
        InputError: no file matches, unreadable image, unequal counts or sizes.
    """
    settings = settings or SolveSettings()
    return solve(collect_images(left, right, board=board, max_views=settings.max_views,
                                detector=settings.detector(stills=True)), settings)


def resolve_session(session: str | Path, *, board: Target | None = None,
                    settings: SolveSettings | None = None,
                    truth_of: str | Path | None = None) -> CalibrationRun:
    """Solve the corners saved in a session file again (other options, no images).

    Args:
        session: a session JSON written by :func:`write_run` (``save_session``) or the
            calibrator node's ``save`` service.
        board: when given, must match the session's target.
        settings: model, fixed coefficients, robustness, gate, views kept.
        truth_of: a synthetic bag whose truth.yaml fills ``truth_errors``.
    """
    settings = settings or SolveSettings()
    return solve(collect_session(session, board=board, truth_of=truth_of,
                                 max_views=settings.max_views), settings)


def solve(collected: CollectedInput, settings: SolveSettings | None = None) -> CalibrationRun:
    """Calibrate gathered views (Zhang + bundle adjustment, or the trihedral method for a
    trihedral target) and apply the quality gate."""
    from calib_ros.calibration.calibrate import (
        calibrate_mono,
        calibrate_stereo,
        gate_advice,
        gate_measures,
    )

    settings = settings or SolveSettings()
    views, target = collected.views, collected.target
    options = settings.options()
    stereo = views.image_size_right is not None
    t1 = time.perf_counter()
    refused: QualityGateError | None = None
    result: Calibration
    try:
        if target.name == "trihedral":
            result, views = _calibrate_trihedral(views, target, options, stereo)
        elif stereo:
            result = calibrate_stereo([(a, b) for a, b in views.pairs if b is not None],
                                      target, options=options)
        else:
            result = calibrate_mono([a for a, _ in views.pairs], target, options=options)
    except QualityGateError as err:
        if not isinstance(err.result, (StereoCalibration, MonoCalibration)):
            raise
        refused, result = err, err.result
    t_solve = time.perf_counter() - t1
    warnings: tuple[str, ...] = ()
    if isinstance(result, StereoCalibration) and target.name != "trihedral":
        from calib_ros.calibration.rig_check import check_rig

        # A swapped rig (the right camera not at +x of the left one) is refused here.
        warnings = check_rig(result.R, result.T, square_m=target.faces[0].pattern.square,
                             swap_remedy="set `swap` (exchange the left and right inputs)")
    t_cv = time.perf_counter()
    cross_validation = _cross_validate(views, target, result, options, settings)
    t_cv = time.perf_counter() - t_cv
    if refused is not None:
        measures = refused.measures
    else:
        measures = gate_measures(result, detections_of(views), target)
    advice = () if target.name == "trihedral" else tuple(
        gate_advice(detections_of(views), target, gate=options.gate))
    truth = collected.truth
    errors = truth_errors(result, truth) if truth is not None else None
    timing = {"detect": collected.elapsed_s, "solve": t_solve,
              "total": collected.elapsed_s + time.perf_counter() - t1}
    if cross_validation is not None:
        timing["cross_validation"] = t_cv
    return CalibrationRun(result=result, views=views, target=target, source=collected.source,
                          measures=measures, refused=refused, truth_errors=errors,
                          timing_s=timing, settings=settings, advice=advice,
                          cross_validation=cross_validation,
                          image_paths=collected.image_paths, warnings=warnings)


def _cross_validate(views: CollectedViews, target: Target, result: Calibration,
                    options: CalibrationOptions,
                    settings: SolveSettings) -> dict[str, Any] | None:
    """k-fold cross-validation (and halves) of the result; None when off (``folds`` 0,
    ``cross_validation`` False, fewer than 10 views without ``folds``, a trihedral)."""
    from calib_ros.calibration import crossval

    folds = crossval.default_folds(len(views.pairs)) if settings.folds is None else (
        settings.folds)
    wanted = settings.cross_validation
    if wanted is None:  # auto: stills and sessions, bags when folds are asked for
        wanted = views.duration_s <= 0 or settings.folds is not None
    if not wanted or folds == 0 or target.name == "trihedral":
        return None
    if isinstance(result, StereoCalibration):
        pairs = [(a, b) for a, b in views.pairs if b is not None]
        cv = crossval.cross_validate_stereo(pairs, target, result, options=options, folds=folds)
    else:
        cv = crossval.cross_validate_mono([a for a, _ in views.pairs], target, result,
                                          options=options, folds=folds)
    return cv.to_json()


def detections_of(views: CollectedViews) -> list[list[Any]]:
    """Per camera, the detections of the views (left, then right when stereo)."""
    left = [a for a, _ in views.pairs]
    if views.image_size_right is None:
        return [left]
    return [left, [b for _, b in views.pairs if b is not None]]


def _calibrate_trihedral(views: CollectedViews, target: Target, options: CalibrationOptions,
                         stereo: bool) -> tuple[Calibration, CollectedViews]:
    """One image (pair) is enough: the view with the most corners seen by both cameras."""
    from calib_ros.calibration.calibrate import (
        calibrate_mono_trihedral,
        calibrate_stereo_trihedral,
    )

    def common(pair: tuple[Any, Any]) -> int:
        a, b = pair
        return len(a) if b is None else len(np.intersect1d(a.point_ids, b.point_ids))

    best = max(views.pairs, key=common)
    used = CollectedViews((best,), views.stats, views.image_size_left, views.image_size_right,
                          views.duration_s, views.slop_ns, views.sample, views.all_kept)
    if stereo and best[1] is not None:
        return calibrate_stereo_trihedral(best[0], best[1], target, options=options), used
    return calibrate_mono_trihedral(best[0], target, options=options), used


@dataclass(frozen=True, slots=True)
class VanishingEstimate:
    """Caprile-Torre intrinsics of one camera (METHODS.md 5, 6) from its chessboard views."""

    f_px: float
    u0: float
    v0: float
    K: tuple[float, ...]
    images: int
    fixed_principal_point: bool


def estimate_vanishing(views: CollectedViews, target: Target) -> dict[str, VanishingEstimate]:
    """Vanishing-point intrinsics per camera (``left``/``right``, or ``camera`` for mono).

    Raises:
        InputError: the target is not a chessboard, or a camera has no complete view.
    """
    from calib_ros.calibration.calibrate import chessboard_grids
    from calib_ros.calibration.vanishing import intrinsics_from_vanishing

    if target.name != "chessboard":
        raise InputError("the vanishing-point method needs a chessboard (rows, columns and "
                         "diagonals of corners)")
    sides = [("left", 0), ("right", 1)] if views.image_size_right is not None else [
        ("camera", 0)]
    out: dict[str, VanishingEstimate] = {}
    for name, k in sides:
        grids = chessboard_grids([p[k] for p in views.pairs if p[k] is not None], target)
        if not grids:
            raise InputError(f"no complete chessboard view in the {name} camera")
        res = intrinsics_from_vanishing(grids, views.image_size_left)
        out[name] = VanishingEstimate(res.f_px, res.u0, res.v0,
                                      tuple(np.asarray(res.K).ravel().tolist()), len(grids),
                                      res.fixed_principal_point)
    return out


# --------------------------------------------------------------------------- truth


def truth_errors(result: Calibration, truth_mapping: Mapping[str, Any]) -> dict[str, Any]:
    """Errors of a result against a synthetic bag's truth.yaml (value and in sigmas)."""
    from calib_ros.io.truth import truth_from_mapping

    truth = truth_from_mapping(dict(truth_mapping))

    def cam_err(cal: MonoCalibration, true: Any) -> dict[str, Any]:
        est = cal.camera
        out: dict[str, Any] = {}
        for name, a, b in (("fx", est.fx, true.fx), ("fy", est.fy, true.fy),
                           ("cx", est.cx, true.cx), ("cy", est.cy, true.cy)):
            s = cal.sigma.get(name, float("nan"))
            out[name] = {"error": a - b, "sigma": s, "error_sigmas": (a - b) / s if s else None}
        for k, name in enumerate(distortion_names(est.distortion_model)):
            tv = true.D[k] if k < len(true.D) else 0.0
            s = cal.sigma.get(name)
            out[name] = {"error": float(est.D[k] - tv), "sigma": s,
                         "error_sigmas": float(est.D[k] - tv) / s if s else None}
        return out

    if isinstance(result, StereoCalibration):
        R_err = rotation_angle(result.R @ truth.R.T)
        return {"left": cam_err(result.left, truth.left),
                "right": cam_err(result.right, truth.right),
                "baseline": {"error": result.baseline_m - truth.baseline,
                             "sigma": result.sigma_baseline_m,
                             "error_sigmas": (result.baseline_m - truth.baseline)
                             / result.sigma_baseline_m},
                "T_error_m": float(np.linalg.norm(result.T - truth.T)),
                "rotation_error_deg": float(np.degrees(R_err))}
    return {"camera": cam_err(result, truth.left)}


# --------------------------------------------------------------------------- outputs


def check_outputs(*, out: Path | None = None, report: Path | None = None,
                  save_session: Path | None = None, create: bool = False) -> None:
    """Refuse output paths that cannot work: a missing session folder, a session path that
    is not a regular file, an output that is not a folder; with ``create`` (just before
    the first file is written) also a report folder that cannot be created or written.
    Without ``create`` nothing is made, so it can run before a long run."""
    from calib_ros.io.atomic import check_replaceable, check_writable_folder

    if save_session is not None:
        parent = save_session.parent
        if not parent.is_dir():
            raise InputError(f"`save_session` {save_session}: folder {parent} does not exist; "
                             "create it or choose another path")
        check_replaceable(save_session)
    for name, path in (("out", out), ("report", report)):
        if path is not None and path.exists() and not path.is_dir():
            raise InputError(f"cannot create output folder {path}: it exists and is not a "
                             f"folder; choose another `{name}`")
    if report is not None and create:
        check_writable_folder(report, what="report folder")


def write_run(run: CalibrationRun, *, out: Path | None = None, report: Path | None = None,
              save_session: Path | None = None, left_name: str = "left",
              right_name: str = "right") -> list[Path]:
    """Write what a run produced; returns the paths written.

    Args:
        run: the run.
        out: folder for ``left.yaml``, ``right.yaml``, ``stereo.yaml`` (or ``camera.yaml``),
            and ``world.yaml`` for a trihedral; not written when the gate refused the run.
        report: folder of the HTML report (written for refused runs too: it shows why).
        save_session: session JSON with the detected corners (re-solve with
            :func:`resolve_session`).
        left_name, right_name: ``camera_name`` in the YAML files.

    Raises:
        InputError: a folder cannot be written (message names the path).
    """
    from calib_ros.io.camera_yaml import (
        check_camera_name,
        write_calibration_dir,
        write_camera_yaml,
    )

    check_camera_name(left_name)
    check_camera_name(right_name)
    check_outputs(out=out, report=report, save_session=save_session, create=True)
    result, views, target = run.result, run.views, run.target
    written: list[Path] = []
    if save_session is not None:
        from calib_ros.io.session import Session
        from calib_ros.io.session import save_session as save

        save(save_session, Session(
            target=target, image_size_left=views.image_size_left,
            image_size_right=views.image_size_right, pairs=tuple(views.pairs),
            source=run.source, detector={"coarse_scale": 0.5}, stats=dict(views.stats),
            created=time.strftime("%Y-%m-%dT%H:%M:%S"), version=1))
        written.append(save_session)
    if out is not None and run.accepted:
        provenance = {"board": target.describe(), "model": run.settings.model,
                      "views": len(views.pairs), "rms_px": round(result.rms_px, 5),
                      "source": run.source, "quality_gate": gate_state(run)}
        if isinstance(result, StereoCalibration):
            written += [Path(p) for p in write_calibration_dir(
                out, result, left_name=left_name, right_name=right_name,
                provenance=provenance)]
        else:
            make_dir(out)
            written.append(Path(write_camera_yaml(out / "camera.yaml",
                                                  result.camera_info(left_name),
                                                  provenance=provenance)))
        if target.name == "trihedral":
            written.append(write_world_frame(out, result))
    if report is not None:
        from calib_ros.calibration.report import write_report
        from calib_ros.calibration.report.measures import gate_thresholds

        verdict = {"verdict": "refused" if run.refused else "accepted",
                   "reasons": list(run.refused.reasons) if run.refused else [],
                   "measures": run.measures,
                   "thresholds": gate_thresholds(run.measures, run.settings.gate)}
        summary = {"source": run.source, "stats": views.stats,
                   "truth_errors": run.truth_errors,
                   "timing_s": {k: round(v, 3) for k, v in run.timing_s.items()},
                   "version": __version__}
        files, images = _view_files(run)
        written.append(Path(write_report(report, result, pairs=list(views.pairs),
                                         target=target, gate=verdict, summary=summary,
                                         sample_images=views.sample if run.stereo else None,
                                         view_files=files, view_images=images,
                                         cross_validation=run.cross_validation)))
    return written


def _view_files(run: CalibrationRun) -> tuple[list[tuple[str, str | None]] | None, Any]:
    """Image inputs: each view's (left, right) file names and a reader of its images
    again (for the report's thumbnails); (None, None) for bags and sessions."""
    paths_all = run.image_paths
    if paths_all is None or not all(0 <= a.stamp_ns < len(paths_all)
                                    for a, _ in run.views.pairs):
        return None, None
    paths = [paths_all[a.stamp_ns] for a, _ in run.views.pairs]

    def read(i: int) -> tuple[Any, Any] | None:
        from calib_ros.io.images import read_image_file  # the one image intake

        left, right = paths[i]
        return read_image_file(left), read_image_file(right) if right is not None else None

    return [(p.name, q.name if q is not None else None) for p, q in paths], read


def gate_state(run: CalibrationRun) -> str:
    """What the files record of the quality gate: ``passed``, ``refused`` or ``off``."""
    if not run.settings.gate.enabled:
        return "off (no quality gate): the result was not checked"
    return "refused" if run.refused is not None else "passed"


def make_dir(path: Path) -> None:
    """Create an output folder, or say which one cannot be created and why."""
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise InputError(f"cannot create output folder {path}: {err.strerror}; choose another "
                         "`out`") from None


def write_world_frame(out: Path, result: Calibration) -> Path:
    """``world.yaml``: the trihedral vertex frame seen from the (left) camera, x_left =
    R x_world + t, the file ``calib-ros track --world`` and the tracker node read."""
    from calib_ros.io.atomic import atomic_write_text

    cal = result.left if isinstance(result, StereoCalibration) else result
    R = rotvec_to_matrix(cal.rvecs[0])
    t = cal.tvecs[0]
    make_dir(out)
    path = out / "world.yaml"
    atomic_write_text(path, "# world frame = the trihedral vertex (METHODS.md 4); "
                      "x_left = R x_world + t\n"
                      "frame_id: trihedral\n"
                      f"R: [{', '.join(repr(float(v)) for v in R.ravel())}]\n"
                      f"t: [{', '.join(repr(float(v)) for v in t)}]\n")
    return path


# --------------------------------------------------------------------------- JSON


def uncertainty_json(run: CalibrationRun) -> dict[str, Any]:
    """Projection sigma per camera (METHODS.md eq. 11.1), white-noise sigmas, advice."""
    from calib_ros.calibration.calibrate import projection_sigma

    result = run.result
    cams = ([("left", result.left), ("right", result.right)]
            if isinstance(result, StereoCalibration) else [("camera", result)])
    proj: dict[str, Any] = {}
    for name, cal in cams:
        ps = projection_sigma(cal, gate=run.settings.gate)
        if ps is not None:
            proj[name] = {"median": ps.median_px, "worst": ps.worst_px, "depth_m": ps.depth_m}
    sigma_model: dict[str, Any] = {name: cal.sigma_model for name, cal in cams}
    if isinstance(result, StereoCalibration):
        sigma_model["baseline"] = result.sigma_baseline_model_m
        sigma_model["rotation_rad"] = np.asarray(result.sigma_rotation_model_rad).tolist()
    out: dict[str, Any] = {"projection_sigma_px": proj, "sigma_model": sigma_model}
    if run.target.name != "trihedral":
        out["advice"] = list(run.advice)
    return out


def camera_json(cal: MonoCalibration) -> dict[str, Any]:
    """One camera's result as JSON-able values."""
    cam = cal.camera
    return {"rms_px": cal.rms_px, "K": cam.K.ravel().tolist(), "D": cam.D.tolist(),
            "distortion_model": cam.distortion_model, "width": cam.image_size[0],
            "height": cam.image_size[1], "sigma": cal.sigma, "outliers": cal.outliers,
            "views": cal.n_views, "init": cal.init_method}


def run_json(run: CalibrationRun) -> dict[str, Any]:
    """The run as one JSON-able mapping (what ``calib-ros calibrate --json`` prints)."""
    result = run.result
    out: dict[str, Any] = {}
    if isinstance(result, StereoCalibration):
        out["left"] = camera_json(result.left)
        out["right"] = camera_json(result.right)
        out["stereo"] = {"rms_px": result.rms_px, "R": result.R.ravel().tolist(),
                         "T": result.T.tolist(), "baseline": result.baseline_m,
                         "sigma_baseline": result.sigma_baseline_m,
                         "sigma_rotation_rad": result.sigma_rotation_rad.tolist(),
                         "epipolar_px": result.epipolar_px,
                         "epipolar_rms_px": result.epipolar_rms_px}
    else:
        out["camera"] = camera_json(result)
    out.update(uncertainty_json(run))
    stats = run.views.stats
    out.update({"views_used": len(run.views.pairs),
                "views_rejected": {k: v for k, v in stats.items()
                                   if k.startswith(("dropped_", "skipped_"))},
                "stats": stats, "measures": run.measures,
                "measure_limits": run.settings.gate.limits(run.measures),
                "timing_s": dict(run.timing_s),
                "quality_gate": gate_state(run).split()[0]})
    if run.warnings:
        out["warnings"] = list(run.warnings)
    if run.views.verdicts:
        out["image_verdicts"] = list(run.views.verdicts)
    if run.cross_validation is not None:
        out["cross_validation"] = run.cross_validation
    if run.truth_errors is not None:
        out["truth_errors"] = run.truth_errors
    if run.target.name == "trihedral":  # the camera in the lab frame of the trihedral vertex
        cal = result.left if isinstance(result, StereoCalibration) else result
        R_cw = rotvec_to_matrix(cal.rvecs[0])
        out["world"] = {"frame": "trihedral vertex", "A_cam": R_cw.T.ravel().tolist(),
                        "r_cam": (-R_cw.T @ cal.tvecs[0]).tolist()}
    if run.refused is not None:
        out["error"] = str(run.refused)
        out["reasons"] = list(run.refused.reasons)
    return out


__all__ = [
    "CalibrationRun",
    "CollectedInput",
    "SolveSettings",
    "VanishingEstimate",
    "calibrate_bag",
    "calibrate_images",
    "camera_json",
    "check_outputs",
    "collect_bag",
    "collect_images",
    "collect_session",
    "detections_of",
    "estimate_vanishing",
    "gate_state",
    "make_dir",
    "resolve_session",
    "run_json",
    "solve",
    "truth_errors",
    "truth_path_of",
    "uncertainty_json",
    "write_run",
    "write_world_frame",
]
