"""``calib-ros calibrate``: calibrate a stereo rig (or one camera).

From a bag, image folders or a saved session; writes camera_info YAML files, a session
and a report.

Argument parsing and printing around one call of :mod:`calib_ros.calibration.api`.
stdout carries only the result (``--json``: one JSON object); progress and
human-readable summaries go to stderr. Exit codes: 0 success, 1 bad input, 2 the
quality gate refused the calibration (the JSON then holds ``error`` and the measures).
"""

from __future__ import annotations

import argparse
import importlib
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from calib_ros.calibration.api import (
    CalibrationRun,
    CollectedInput,
    SolveSettings,
    check_outputs,
    collect_bag,
    collect_images,
    collect_session,
    estimate_vanishing,
    run_json,
    solve,
    truth_path_of,
    write_run,
)
from calib_ros.calibration.gate import QualityGate
from calib_ros.calibration.views import DEFAULT_LEFT_TOPIC, DEFAULT_RIGHT_TOPIC, CollectedViews
from calib_ros.cli.main import cli_message
from calib_ros.core.camera import DISTORTION_NAMES
from calib_ros.core.errors import CalibError, InputError
from calib_ros.core.results import StereoCalibration
from calib_ros.core.targets import BOARD_TYPES, Target, make_target
from calib_ros.io.camera_yaml import check_camera_name
from calib_ros.io.json_text import json_text

_GATE = QualityGate()


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Add the ``calibrate`` verb's options to its sub-parser.

    Args:
        p: the verb's argparse sub-parser.
    """
    src = p.add_argument_group("input (one of)")
    src.add_argument("--bag", type=Path, help="rosbag2 folder, bare .mcap or .db3 folder")
    src.add_argument("--left-images", help="glob of left images (quote it), paired by sorted name")
    src.add_argument("--right-images", help="glob of right images")
    src.add_argument("--images", help="glob of images of one camera (mono calibration)")
    src.add_argument("--session", type=Path, help="re-solve a session saved with --save-session")
    p.add_argument("--left-topic", default=DEFAULT_LEFT_TOPIC)
    p.add_argument("--right-topic", default=DEFAULT_RIGHT_TOPIC)
    p.add_argument("--topic", help="one image topic: mono calibration from a bag")
    p.add_argument("--slop-ms", type=float, help="stereo pairing tolerance (default half a frame)")
    p.add_argument("--swap", action="store_true",
                   help="the left inputs come from the right camera: exchange left and right "
                        "(a rig whose right camera is not at +x of the left one is refused)")
    b = p.add_argument_group("target (cols x rows count INNER corners; lengths in metres)")
    b.add_argument("--board", choices=BOARD_TYPES, help="default: from the bag's truth.yaml, "
                   "else chessboard")
    b.add_argument("--cols", type=int)
    b.add_argument("--rows", type=int)
    b.add_argument("--square", type=float)
    b.add_argument("--marker", type=float, default=0.0, help="ChArUco marker side (m)")
    b.add_argument("--dictionary", default="DICT_5X5_100", help="ChArUco dictionary")
    b.add_argument("--face-board", choices=("charuco", "chessboard"), default="charuco",
                   help="pattern of the three trihedral faces")
    m = p.add_argument_group("model")
    m.add_argument("--method", choices=("zhang", "vanishing"), default="zhang",
                   help="zhang: full calibration (trihedral boards: one image is enough); "
                   "vanishing: report the Caprile-Torre intrinsics estimate of chessboard views")
    m.add_argument("--model", choices=("plumb_bob", "rational_polynomial", "equidistant", "auto"),
                   default="plumb_bob",
                   help="lens model (equidistant: fisheye / wide-angle beyond ~120 deg, k1..k4; "
                   "auto: chosen from the views by their field of view and k-fold held-out "
                   "error, the reason printed and in --json's model_choice)")
    m.add_argument("--fix", nargs="*", default=None, metavar="COEF",
                   help="distortion coefficients held at 0 "
                   f"(default: k3 for plumb_bob; names {DISTORTION_NAMES})")
    m.add_argument("--rect-half-fov", type=float, default=65.0, metavar="DEG",
                   help="equidistant stereo: half field of view kept across the width of the "
                   "rectified images (P1, P2 focal = (w/2) / tan(DEG); default 65, at most 85)")
    m.add_argument("--free-skew", action="store_true", help="estimate skew (default 0)")
    m.add_argument("--equal-focal", action="store_true", help="estimate one focal length fx = fy")
    m.add_argument("--no-robust", action="store_true", help="plain least squares, no outlier "
                   "rejection")
    s = p.add_argument_group("view selection and quality gate")
    s.add_argument("--max-views", type=int, default=60, help="views used by the solve")
    s.add_argument("--workers", type=int, help="detection processes (default: all cores)")
    s.add_argument("--no-skip", action="store_true", help="run the detector on every frame "
                   "(no similarity or motion skip, no minimum interval)")
    s.add_argument("--min-views", type=int, default=_GATE.min_views)
    s.add_argument("--max-rms", type=float, default=_GATE.max_rms_px, help="px")
    s.add_argument("--max-epipolar", type=float, default=_GATE.max_epipolar_px, help="px")
    s.add_argument("--no-gate", action="store_true", help="write the result even if the "
                   "quality gate refuses it")
    s.add_argument("--folds", type=int, help="k-fold cross-validation of the result "
                   "(default 5 from 10 views on for image files and sessions; bags only "
                   "when --folds is given)")
    s.add_argument("--no-cross-validation", action="store_true",
                   help="skip the out-of-sample figures (k-fold cross-validation, halves)")
    o = p.add_argument_group("output")
    o.add_argument("--out", type=Path, help="folder for left.yaml, right.yaml, stereo.yaml")
    o.add_argument("--left-name", default="left", help="camera_name in left.yaml")
    o.add_argument("--right-name", default="right", help="camera_name in right.yaml")
    o.add_argument("--save-session", type=Path, help="write the detected corners (JSON)")
    o.add_argument("--report", type=Path, help="report folder (default OUT/report)")
    o.add_argument("--no-report", action="store_true")
    o.add_argument("--compare-truth", action="store_true",
                   help="compare with the bag's truth.yaml (synthetic bags)")
    o.add_argument("--json", action="store_true", help="one JSON object on stdout")
    o.add_argument("--no-progress", action="store_true")


def _board_given(args: argparse.Namespace) -> bool:
    """Any board option on the command line (then a truth.yaml's board is not used)."""
    return any(v is not None for v in (args.board, args.cols, args.rows, args.square))


def _board_complete(args: argparse.Namespace) -> bool:
    """--cols, --rows and --square all given (a truth.yaml is then not needed)."""
    return all(v is not None for v in (args.cols, args.rows, args.square))


def _target(args: argparse.Namespace) -> Target | None:
    """The board of the command line, completed from a bag's truth.yaml.

    None when none is given and a session or a truth.yaml supplies it (the library then
    reads it). No silent default for chessboard and ChArUco (the trihedral target has
    fixed defaults).

    Args:
        args: the parsed command line.

    Returns:
        The target, or None when the library reads it from the session or truth.yaml.

    Raises:
        InputError: the board is only partly given.
    """
    truth = truth_path_of(args.bag) if args.bag is not None else None
    if not _board_given(args) and (args.session is not None or truth is not None):
        return None
    known: dict[str, Any] = {}
    if truth is not None and not _board_complete(args):
        from calib_ros.io.truth import load_truth_header

        known = dict(load_truth_header(truth).get("board") or {})
    board = args.board or str(known.get("type", "chessboard"))
    if known.get("type", board) != board:
        known = {}
    if board == "trihedral":
        known = {"cols": 5, "rows": 4, "square": 0.04, **known}
    values: dict[str, Any] = {k: getattr(args, k) if getattr(args, k) is not None else known.get(k)
              for k in ("cols", "rows", "square")}
    missing = [f"--{k}" for k, v in values.items() if v is None]
    if missing:
        raise InputError(f"the board is not fully given: pass {' '.join(missing)} (--cols and "
                         "--rows count inner corners, --square is the square side in metres, "
                         "e.g. --cols 9 --rows 6 --square 0.025); only a bag's truth.yaml or "
                         "--session supplies them")
    marker = args.marker or float(known.get("marker", 0.0))
    return make_target(board, int(values["cols"]), int(values["rows"]), float(values["square"]),
                       marker=marker, dictionary=args.dictionary, face_board=args.face_board)


def _settings(args: argparse.Namespace) -> SolveSettings:
    gate = QualityGate(enabled=not args.no_gate, min_views=args.min_views,
                       max_rms_px=args.max_rms, max_epipolar_px=args.max_epipolar)
    return SolveSettings(model=args.model, fix=None if args.fix is None else tuple(args.fix),
                         free_skew=args.free_skew, equal_focal=args.equal_focal,
                         robust=not args.no_robust, gate=gate, max_views=args.max_views,
                         folds=args.folds,
                         cross_validation=False if args.no_cross_validation else None,
                         rect_half_fov_deg=args.rect_half_fov)


class _Progress:
    """tqdm bar on stderr over bag segments.

    Created at the first report, which gives the number of segments.
    """

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self.bar: Any = None

    def __call__(self, counts: dict[str, float]) -> None:
        if not self.enabled:
            return
        if self.bar is None:
            from tqdm import tqdm
            self.bar = tqdm(total=int(counts["segments_total"]), unit="seg", file=sys.stderr,
                            desc="reading bag", leave=False)
        self.bar.set_postfix(frames=counts["frames"], boards=counts["boards"],
                             kept=counts["kept"], coverage=f"{100 * counts['coverage']:.0f}%",
                             refresh=False)
        self.bar.update(int(counts["segments"]) - self.bar.n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _collect(args: argparse.Namespace, settings: SolveSettings) -> CollectedInput:
    """The views of the chosen input."""
    board = _target(args)
    if args.session is not None:
        return collect_session(args.session, board=board,
                               truth_of=args.bag if args.compare_truth else None,
                               max_views=settings.max_views)
    if args.bag is not None:
        bar = _Progress(not args.no_progress and sys.stderr.isatty())
        report = not args.no_report and (args.report is not None or args.out is not None)
        try:
            return collect_bag(
                args.bag, board=board, left_topic=args.topic or args.left_topic,
                right_topic=None if args.topic else args.right_topic,
                slop_s=None if args.slop_ms is None else args.slop_ms / 1000.0,
                max_views=settings.max_views, workers=args.workers, skip=not args.no_skip,
                compare_truth=args.compare_truth, progress=bar,
                prepare=(lambda: importlib.import_module("calib_ros.calibration.report"))
                if report else None, detector=settings.detector(stills=False))
        finally:
            bar.close()
    if args.compare_truth:
        raise InputError("--compare-truth needs a bag with a truth.yaml (--bag)")
    if board is None:
        raise InputError("give the board: --board, --cols, --rows, --square")
    if args.left_images or args.right_images:
        if not (args.left_images and args.right_images):
            raise InputError("--left-images and --right-images go together")
        return collect_images(args.left_images, args.right_images, board=board,
                              max_views=settings.max_views,
                              detector=settings.detector(stills=True),
                              progress=_image_progress(args))
    if args.images:
        return collect_images(args.images, None, board=board, max_views=settings.max_views,
                              detector=settings.detector(stills=True),
                              progress=_image_progress(args))
    raise InputError("give an input: --bag PATH, --left-images/--right-images GLOB, "
                     "--images GLOB or --session FILE")


def _image_progress(args: argparse.Namespace) -> Any:
    """A progress callback (done, total) drawing a tqdm bar on a terminal, else None."""
    if args.no_progress or not sys.stderr.isatty():
        return None
    from tqdm import tqdm

    bar: list[Any] = []

    def update(done: int, total: int) -> None:
        if not bar:
            bar.append(tqdm(total=total, unit="image", file=sys.stderr, desc="detecting",
                            leave=False))
        bar[0].update(done - bar[0].n)
        if done == total:
            bar[0].close()

    return update


def _vanishing(args: argparse.Namespace, views: CollectedViews, target: Target) -> int:
    """--method vanishing: print the Caprile-Torre intrinsics of each camera."""
    estimates = estimate_vanishing(views, target)
    if args.json:
        out: dict[str, Any] = {"method": "vanishing"}
        for name, e in estimates.items():
            out[name] = {"f_px": e.f_px, "u0": e.u0, "v0": e.v0, "K": list(e.K),
                         "images": e.images, "fixed_principal_point": e.fixed_principal_point}
        print(json_text(out))
        return 0
    for name, e in estimates.items():
        print(f"{name}: f {e.f_px:.2f} px, principal point ({e.u0:.2f}, {e.v0:.2f}) "
              f"from {e.images} board images", file=sys.stderr)
    return 0


def _print_summary(run: CalibrationRun, timing: dict[str, float]) -> None:
    def line(s: str = "") -> None:
        print(s, file=sys.stderr)

    result, views, errors = run.result, run.views, run.truth_errors
    st = views.stats
    line(f"frames read {st.get('frames', 0)}, boards found {st.get('boards_found', 0)}, "
         f"views kept {views.all_kept}, used {len(views.pairs)}")
    for v in views.verdicts:  # image inputs: every file not used, with the reason
        if v["verdict"] != "used":
            line(f"  not used: {' + '.join(v['files'])}: {v['verdict']}")
    if run.model_choice is not None:
        line(f"model auto: {run.model_choice.model} ({run.model_choice.reason})")
    cams = [("left", result.left), ("right", result.right)] if isinstance(
        result, StereoCalibration) else [("camera", result)]
    for name, cal in cams:
        c = cal.camera
        sg = cal.sigma
        line(f"{name:6s} fx {c.fx:9.3f} ±{sg.get('fx', 0):.3f}"
             f"  fy {c.fy:9.3f} ±{sg.get('fy', 0):.3f}"
             f"  cx {c.cx:8.3f} ±{sg.get('cx', 0):.3f}  cy {c.cy:8.3f} ±{sg.get('cy', 0):.3f}"
             f"  rms {cal.rms_px:.3f} px  outliers {cal.outliers}")
        line(f"       D ({c.distortion_model}) = {np.array2string(c.D, precision=5)}")
        if errors is not None:
            e = errors.get(name)
            if e:
                line("       vs truth: " + "  ".join(
                    f"{k} {v['error']:+.3f}" + (f" ({v['error_sigmas']:+.1f}σ)"
                                                if v.get("error_sigmas") is not None else "")
                    for k, v in e.items() if k in ("fx", "fy", "cx", "cy")))
    if isinstance(result, StereoCalibration):
        line(f"stereo baseline {1000 * result.baseline_m:.3f} mm ±"
             f"{1000 * result.sigma_baseline_m:.3f}  T {np.array2string(result.T, precision=5)}"
             f"  epipolar {result.epipolar_px:.3f} px  rms {result.rms_px:.3f} px")
        if errors is not None:
            b = errors["baseline"]
            line(f"       vs truth: baseline {1000 * b['error']:+.3f} mm "
                 f"({b['error_sigmas']:+.1f}σ), rotation {errors['rotation_error_deg']:.4f} deg")
    cv = run.cross_validation
    if cv is not None:
        epi = (f", epipolar {cv['epipolar_px']:.3f} px (in-sample {result.epipolar_px:.3f})"
               if isinstance(result, StereoCalibration) else "")
        line(f"out-of-sample ({cv['folds']}-fold cross-validation, held-out views): "
             f"reprojection {cv['reprojection_px']:.3f} px (in-sample rms {result.rms_px:.3f})"
             f"{epi}")
        h = cv.get("halves")
        if h:
            worst = max(h["z"], key=lambda k: abs(h["z"][k]) if np.isfinite(h["z"][k]) else -1)
            line(f"halves ({h['views'][0]} + {h['views'][1]} views calibrated apart): |z| <= 2 "
                 f"for {100 * h['fraction_within_2']:.0f} % of {', '.join(h['z'])}; "
                 f"largest {worst} {h['z'][worst]:+.2f}")
    line("time " + ", ".join(f"{k} {v:.2f}" + ("x" if k == "realtime_factor" else " s")
                             for k, v in timing.items()))


def run(args: argparse.Namespace) -> int:
    """Run ``calib-ros calibrate``; with ``--json`` an error is also printed as JSON.

    Args:
        args: the parsed command line.

    Returns:
        The exit code (0: calibrated and written).

    Raises:
        CalibError: bad input (exit code 1) or a refusal by the quality gate (2).
    """
    try:
        return _run(args)
    except CalibError as err:
        if args.json:  # stdout still carries one JSON object
            message = cli_message(str(err))
            print(json_text({"error": message, "exit_code": err.exit_code,
                              "reasons": [cli_message(r) for r in getattr(err, "reasons", ())]
                              or [message],
                              "measures": getattr(err, "measures", {})}, default=float))
        raise


def _run(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    if args.swap:  # the left inputs come from the right camera
        args.left_topic, args.right_topic = args.right_topic, args.left_topic
        args.left_images, args.right_images = args.right_images, args.left_images
    check_camera_name(args.left_name)
    check_camera_name(args.right_name)
    report_dir = None if args.no_report else (
        args.report or (args.out / "report" if args.out is not None else None))
    check_outputs(out=args.out, report=report_dir, save_session=args.save_session)
    settings = _settings(args)
    collected = _collect(args, settings)
    if args.method == "vanishing":
        return _vanishing(args, collected.views, collected.target)
    calibration = solve(collected, settings)
    if args.no_gate:
        print("warning: --no-gate: the quality gate is off; the files written record it "
              "(quality_gate: off)", file=sys.stderr)
    t_write = time.perf_counter()
    written = write_run(calibration, out=args.out, report=report_dir,
                        save_session=args.save_session, left_name=args.left_name,
                        right_name=args.right_name)
    timing = {k: v for k, v in calibration.timing_s.items() if k != "total"}
    timing.update({"write": time.perf_counter() - t_write, "total": time.perf_counter() - t0})
    if calibration.views.duration_s > 0:
        timing["realtime_factor"] = calibration.views.duration_s / timing["total"]
    if not args.json:
        _print_summary(calibration, timing)
    for warning in calibration.warnings:
        print(f"warning: {warning}", file=sys.stderr)
    for advice in calibration.advice:  # coverage advice, never a refusal
        print(f"advice: {advice}", file=sys.stderr)
    if calibration.refused is not None:
        print(f"error: {calibration.refused}", file=sys.stderr)
    else:
        for w in written:
            print(f"wrote {w}", file=sys.stderr)
    if args.json:
        out = run_json(calibration)
        out["timing_s"] = timing
        out["written"] = [str(w) for w in written]
        print(json_text(out))
    return calibration.refused.exit_code if calibration.refused is not None else 0

