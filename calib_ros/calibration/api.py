"""The calibration pipeline as one library call.

Bag, image folders or saved session in, a :class:`CalibrationRun` out.

``calib-ros calibrate``, the examples and Python users (notebooks, lab pipelines) all call
:func:`calibrate_bag`, :func:`calibrate_images` or :func:`resolve_session`, then
:func:`write_run` for the files. No argparse and no ROS here: options are typed keyword
arguments, and every error is a :class:`~calib_ros.core.errors.CalibError` whose message
names the keyword argument to change.

The solver's modules (numpy and OpenCV only, no scipy for the pinhole models) are imported
while the bag's detection workers run (``prepare``), so their import costs no wall time on
the bag path.
"""

from __future__ import annotations

import glob
import importlib
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from calib_ros.calibration.detection import DetectorOptions
from calib_ros.calibration.export import (
    camera_json,
    check_outputs,
    gate_state,
    make_dir,
    run_json,
    truth_errors,
    uncertainty_json,
    write_run,
    write_world_frame,
)
from calib_ros.calibration.run import Calibration, CalibrationRun, CollectedInput, SolveSettings
from calib_ros.calibration.views import (
    DEFAULT_LEFT_TOPIC,
    DEFAULT_RIGHT_TOPIC,
    CollectedViews,
    OfflineOptions,
    collect_from_images,
    collect_views,
)
from calib_ros.core.errors import InputError, QualityGateError
from calib_ros.core.results import MonoCalibration, StereoCalibration
from calib_ros.core.targets import Target

if TYPE_CHECKING:
    from calib_ros.calibration.calibrate import CalibrationOptions
    from calib_ros.calibration.model_choice import ModelChoice

ProgressCallback = Callable[[dict[str, float]], None]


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
    # A synthetic bag's truth.yaml holds every frame's corners (MBs): read once, when
    # used, and only what comes before them.
    from calib_ros.io.truth import load_truth_header
    return load_truth_header(path)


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
    importlib.import_module("calib_ros.calibration.calibrate")  # no scipy: numpy and cv2


def _warm(prepare: Callable[[], object] | None) -> None:
    """Import what the solve needs (and what ``prepare`` imports) ahead of time."""
    _import_solver()
    if prepare is not None:
        prepare()


# --------------------------------------------------------------------------- pipelines


def collect_bag(bag: str | Path, *, board: Target | None = None,
                left_topic: str = DEFAULT_LEFT_TOPIC,
                right_topic: str | None = DEFAULT_RIGHT_TOPIC, slop_s: float | None = None,
                max_views: int = 60, workers: int | None = None, skip: bool = True,
                compare_truth: bool = False, progress: ProgressCallback | None = None,
                prepare: Callable[[], object] | None = None,
                detector: DetectorOptions | None = None) -> CollectedInput:
    """Read a bag and select its views.

    Arguments as for :func:`calibrate_bag`; ``detector``: None for
    :meth:`SolveSettings.detector` of the default model.
    """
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
    """Detect the board in image files and select the views.

    Arguments as for :func:`calibrate_images`; ``detector``: None for
    :meth:`SolveSettings.detector` of the default model; ``prepare``: called in a thread while
    the images are decoded; ``progress(done, total)``: called as image pairs are detected.
    """
    t0 = time.perf_counter()
    left_paths = _paths(left)
    right_paths = _paths(right) if right is not None else None
    # Decoding and detection release the GIL: the solver's modules are imported meanwhile.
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
    """The views of a saved session file.

    Arguments as for :func:`resolve_session`; ``truth_of``: a bag whose truth.yaml the result
    is compared with; at most ``max_views`` well-spread views are kept, chosen as for a bag
    (the solve's cost grows with the views).
    """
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
        left_topic: the left (or only) camera's image topic.
        right_topic: the right camera's image topic; None: mono calibration of left_topic.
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
        left: a glob pattern or a list of the left (or only) camera's image paths.
        right: the same for the right camera; None: mono calibration.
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
    """Calibrate gathered views and apply the quality gate.

    Zhang + bundle adjustment, or the trihedral method for a trihedral target.

    Args:
        collected: the views and target (from a ``collect_*`` function).
        settings: how to solve (default :class:`SolveSettings`).

    Returns:
        The run (refused runs too: see ``CalibrationRun.refused``).
    """
    from calib_ros.calibration.calibrate import (
        calibrate_mono,
        calibrate_stereo,
        gate_advice,
        gate_measures,
    )

    settings = settings or SolveSettings()
    views, target = collected.views, collected.target
    choice = None
    t1 = time.perf_counter()
    if settings.model == "auto":
        choice = _choose_model(views, target, settings)
        settings = replace(settings, model=choice.model)
    t_choice = time.perf_counter() - t1
    options = settings.options()
    stereo = views.image_size_right is not None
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
    t_solve = time.perf_counter() - t1 - t_choice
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
    if choice is not None:
        timing["model_choice"] = t_choice
    return CalibrationRun(result=result, views=views, target=target, source=collected.source,
                          measures=measures, refused=refused, truth_errors=errors,
                          timing_s=timing, settings=settings, advice=advice,
                          cross_validation=cross_validation,
                          image_paths=collected.image_paths, warnings=warnings,
                          model_choice=choice)


def _choose_model(views: CollectedViews, target: Target,
                  settings: SolveSettings) -> ModelChoice:
    """``model="auto"``: the model for these views (a trihedral's one image: plumb_bob)."""
    from calib_ros.calibration.model_choice import ModelChoice, choose_model

    if target.name == "trihedral":
        return ModelChoice("plumb_bob", "trihedral target: one image, no model comparison "
                           "(give --model for another)", float("nan"), float("nan"))
    return choose_model(detections_of(views), target,
                        options_for=lambda m: replace(settings, model=m).options())


def _cross_validate(views: CollectedViews, target: Target, result: Calibration,
                    options: CalibrationOptions,
                    settings: SolveSettings) -> dict[str, Any] | None:
    """k-fold cross-validation (and halves) of the result.

    None when off (``folds`` 0, ``cross_validation`` False, fewer than 10 views without
    ``folds``, a trihedral).
    """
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
    from calib_ros.calibration.single_image import (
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
        seen = [d for d in (p[k] for p in views.pairs) if d is not None]
        grids = chessboard_grids(seen, target)
        if not grids:
            raise InputError(f"no complete chessboard view in the {name} camera")
        res = intrinsics_from_vanishing(grids, views.image_size_left)
        out[name] = VanishingEstimate(res.f_px, res.u0, res.v0,
                                      tuple(np.asarray(res.K).ravel().tolist()), len(grids),
                                      res.fixed_principal_point)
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
