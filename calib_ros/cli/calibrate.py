"""``calib-ros calibrate``: calibrate a stereo rig (or one camera) from a bag, image
folders or a saved session; write camera_info YAML files, a session and a report.

stdout carries only the result (``--json``: one JSON object); progress and
human-readable summaries go to stderr. Exit codes: 0 success, 1 bad input, 2 the
quality gate refused the calibration (the JSON then holds ``error`` and the measures).

The solver (:mod:`calib_ros.calibration.calibrate`, scipy) and the report (matplotlib) are
imported inside the functions that use them: ``--bag`` starts its detection workers first
and imports them while the workers run (``collect_views(prepare=...)``).
"""

from __future__ import annotations

import argparse
import glob
import importlib
import json
import logging
import sys
import time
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
from calib_ros.core.camera import DISTORTION_NAMES, ParameterMask
from calib_ros.core.errors import CalibError, InputError, QualityGateError
from calib_ros.core.results import MonoCalibration, StereoCalibration
from calib_ros.core.rotation import rotation_angle, rotvec_to_matrix
from calib_ros.core.targets import BOARD_TYPES, Target, make_target
from calib_ros.io.camera_yaml import check_camera_name, write_calibration_dir, write_camera_yaml

if TYPE_CHECKING:
    from calib_ros.calibration.calibrate import CalibrationOptions

_log = logging.getLogger("calib_ros.cli")
_GATE = QualityGate()


def add_arguments(p: argparse.ArgumentParser) -> None:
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
    m.add_argument("--model", choices=("plumb_bob", "rational_polynomial"), default="plumb_bob")
    m.add_argument("--fix", nargs="*", default=None, metavar="COEF",
                   help="distortion coefficients held at 0 "
                   f"(default: k3; names {DISTORTION_NAMES})")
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


def _target(args: argparse.Namespace, truth_board: dict[str, Any] | None) -> Target:
    if truth_board is not None and not _board_given(args):
        from calib_ros.core.targets import target_from_description
        return target_from_description(truth_board)
    board = args.board or "chessboard"
    defaults = {"chessboard": (9, 6, 0.03), "charuco": (8, 5, 0.04),
                "trihedral": (5, 4, 0.04)}[board]
    def pick(value: Any, default: Any) -> Any:
        return default if value is None else value

    return make_target(board, pick(args.cols, defaults[0]), pick(args.rows, defaults[1]),
                       pick(args.square, defaults[2]), marker=args.marker,
                       dictionary=args.dictionary, face_board=args.face_board)


def _write_world_frame(out: Path, result: StereoCalibration | MonoCalibration) -> Path:
    """``world.yaml``: the trihedral vertex frame seen from the (left) camera, x_left =
    R x_world + t, the file ``calib-ros track --world`` and the tracker node read."""
    from calib_ros.io.atomic import atomic_write_text

    cal = result.left if isinstance(result, StereoCalibration) else result
    R = rotvec_to_matrix(cal.rvecs[0])
    t = cal.tvecs[0]
    _make_dir(out)
    path = out / "world.yaml"
    atomic_write_text(path, "# world frame = the trihedral vertex (METHODS.md 4); "
                      "x_left = R x_world + t\n"
                      "frame_id: trihedral\n"
                      f"R: [{', '.join(repr(float(v)) for v in R.ravel())}]\n"
                      f"t: [{', '.join(repr(float(v)) for v in t)}]\n")
    return path


def _make_dir(path: Path) -> None:
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise InputError(f"cannot create output folder {path}: {err.strerror}; choose another "
                         "--out") from None


def _board_given(args: argparse.Namespace) -> bool:
    """Any board option on the command line (then a truth.yaml's board is not used)."""
    return any(v is not None for v in (args.board, args.cols, args.rows, args.square))


def _truth_path(args: argparse.Namespace) -> Path | None:
    if args.bag is None:
        return None
    cand = args.bag / "truth.yaml" if args.bag.is_dir() else args.bag.parent / "truth.yaml"
    return cand if cand.exists() else None


def _glob(pattern: str) -> list[Path]:
    return [Path(p) for p in sorted(glob.glob(pattern))]


class _Progress:
    """tqdm bar on stderr over bag segments (created at the first report, which gives the
    number of segments)."""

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


def _import_solver(report: bool) -> None:
    """Import the solver (scipy) and, when a report will be written, matplotlib."""
    importlib.import_module("calib_ros.calibration.calibrate")
    if report:
        importlib.import_module("calib_ros.io.report")


def _collect(args: argparse.Namespace, target: Target) -> tuple[CollectedViews, dict[str, Any]]:
    """Gather detections from the chosen input; return them and a description of the source."""
    detector = DetectorOptions(coarse_scale=0.5)
    if args.bag is not None:
        stereo = args.topic is None
        opts = OfflineOptions(
            left_topic=args.topic or args.left_topic,
            right_topic=args.right_topic if stereo else None,
            slop_ns=None if args.slop_ms is None else int(args.slop_ms * 1e6),
            detector=detector, workers=args.workers, skip_similar=not args.no_skip,
            skip_moving=not args.no_skip,
            min_interval_s=0.0 if args.no_skip else OfflineOptions().min_interval_s,
            max_views=args.max_views)
        bar = _Progress(not args.no_progress and sys.stderr.isatty())
        try:
            views = collect_views(args.bag, target, options=opts, progress=bar,
                                  prepare=lambda: _import_solver(not args.no_report))
        finally:
            bar.close()
        source = {"bag": str(args.bag), "left_topic": opts.left_topic,
                  "right_topic": opts.right_topic}
        return views, source
    if args.left_images or args.right_images:
        if not (args.left_images and args.right_images):
            raise InputError("--left-images and --right-images go together")
        views = collect_from_images(_glob(args.left_images), _glob(args.right_images), target,
                                    detector=DetectorOptions(), max_views=args.max_views)
        return views, {"left_images": args.left_images, "right_images": args.right_images}
    if args.images:
        views = collect_from_images(_glob(args.images), None, target,
                                    detector=DetectorOptions(), max_views=args.max_views)
        return views, {"images": args.images}
    raise InputError("give an input: --bag PATH, --left-images/--right-images GLOB, "
                     "--images GLOB or --session FILE")


def _options(args: argparse.Namespace) -> CalibrationOptions:
    from calib_ros.calibration.calibrate import CalibrationOptions

    fix = ("k3",) if args.fix is None else tuple(args.fix)
    if args.model == "rational_polynomial" and args.fix is None:
        fix = ()
    gate = QualityGate(enabled=not args.no_gate, min_views=args.min_views,
                       max_rms_px=args.max_rms, max_epipolar_px=args.max_epipolar)
    return CalibrationOptions(model=args.model, mask=ParameterMask(
        fix_skew=not args.free_skew, equal_focal=args.equal_focal, fix_distortion=fix),
        robust=not args.no_robust, gate=gate)


def _camera_json(cal: MonoCalibration) -> dict[str, Any]:
    cam = cal.camera
    return {"rms_px": cal.rms_px, "K": cam.K.ravel().tolist(), "D": cam.D.tolist(),
            "distortion_model": cam.distortion_model, "width": cam.image_size[0],
            "height": cam.image_size[1], "sigma": cal.sigma, "outliers": cal.outliers,
            "views": cal.n_views, "init": cal.init_method}


def _stereo_json(st: StereoCalibration) -> dict[str, Any]:
    return {"rms_px": st.rms_px, "R": st.R.ravel().tolist(), "T": st.T.tolist(),
            "baseline": st.baseline_m, "sigma_baseline": st.sigma_baseline_m,
            "sigma_rotation_rad": st.sigma_rotation_rad.tolist(),
            "epipolar_px": st.epipolar_px, "epipolar_rms_px": st.epipolar_rms_px}


def _uncertainty_json(result: StereoCalibration | MonoCalibration,
                      detections: list[list[Any]], target: Target,
                      options: CalibrationOptions) -> dict[str, Any]:
    """Projection sigma per camera (METHODS.md eq. 11.1), white-noise sigmas, coverage advice."""
    from calib_ros.calibration.calibrate import gate_advice, projection_sigma

    cams = ([("left", result.left), ("right", result.right)]
            if isinstance(result, StereoCalibration) else [("camera", result)])
    proj: dict[str, Any] = {}
    for name, cal in cams:
        ps = projection_sigma(cal, gate=options.gate)
        if ps is not None:
            proj[name] = {"median": ps.median_px, "worst": ps.worst_px, "depth_m": ps.depth_m}
    out: dict[str, Any] = {"projection_sigma_px": proj,
                           "sigma_model": {name: cal.sigma_model for name, cal in cams}}
    if isinstance(result, StereoCalibration):
        out["sigma_model"]["baseline"] = result.sigma_baseline_model_m
        out["sigma_model"]["rotation_rad"] = np.asarray(result.sigma_rotation_model_rad).tolist()
    if target.name != "trihedral":
        out["advice"] = list(gate_advice(detections, target, gate=options.gate))
    return out


def _print_advice(detections: list[list[Any]], target: Target,
                  options: CalibrationOptions) -> None:
    """Coverage advice (never a refusal) on stderr."""
    if target.name == "trihedral":
        return
    from calib_ros.calibration.calibrate import gate_advice

    for a in gate_advice(detections, target, gate=options.gate):
        print(f"advice: {a}", file=sys.stderr)


def _calibrate_trihedral(views: CollectedViews, target: Target, options: CalibrationOptions,
                         stereo: bool) -> tuple[StereoCalibration | MonoCalibration,
                                                CollectedViews]:
    """One image (pair) is enough: use the view with the most corners seen by both cameras."""
    from calib_ros.calibration.calibrate import calibrate_mono_trihedral, calibrate_stereo_trihedral

    def common(pair: tuple[Any, Any]) -> int:
        a, b = pair
        return len(a) if b is None else len(np.intersect1d(a.point_ids, b.point_ids))

    best = max(views.pairs, key=common)
    _log.info("trihedral calibration from the view at stamp %d (%d corners)",
              best[0].stamp_ns, common(best))
    used = CollectedViews((best,), views.stats, views.image_size_left, views.image_size_right,
                          views.duration_s, views.slop_ns, views.sample, views.all_kept)
    if stereo and best[1] is not None:
        return calibrate_stereo_trihedral(best[0], best[1], target, options=options), used
    return calibrate_mono_trihedral(best[0], target, options=options), used


def _report_vanishing(args: argparse.Namespace, views: CollectedViews, target: Target) -> int:
    """--method vanishing: Caprile-Torre intrinsics of each camera (METHODS.md 5, 6)."""
    from calib_ros.calibration.calibrate import chessboard_grids
    from calib_ros.calibration.vanishing import intrinsics_from_vanishing

    if target.name != "chessboard":
        raise InputError("--method vanishing needs a chessboard (rows, columns and diagonals "
                         "of corners); use --board chessboard")
    out: dict[str, Any] = {"method": "vanishing"}
    sides = [("left", 0), ("right", 1)] if views.image_size_right is not None else [
        ("camera", 0)]
    for name, k in sides:
        dets = [p[k] for p in views.pairs if p[k] is not None]
        grids = chessboard_grids(dets, target)
        if not grids:
            raise InputError(f"no complete chessboard view in the {name} camera")
        res = intrinsics_from_vanishing(grids, views.image_size_left)
        out[name] = {"f_px": res.f_px, "u0": res.u0, "v0": res.v0,
                     "K": np.asarray(res.K).ravel().tolist(), "images": len(grids),
                     "fixed_principal_point": res.fixed_principal_point}
        if not args.json:
            print(f"{name}: f {res.f_px:.2f} px, principal point ({res.u0:.2f}, {res.v0:.2f}) "
                  f"from {len(grids)} board images", file=sys.stderr)
    if args.json:
        print(json.dumps(out))
    return 0


def truth_errors(result: StereoCalibration | MonoCalibration,
                 truth_mapping: dict[str, Any]) -> dict[str, Any]:
    """Errors of a result against a synthetic bag's truth.yaml (value and in sigmas)."""
    from calib_ros.io.truth import truth_from_mapping

    truth = truth_from_mapping(truth_mapping)

    def cam_err(cal: MonoCalibration, true: Any) -> dict[str, Any]:
        est = cal.camera
        out: dict[str, Any] = {}
        for name, a, b in (("fx", est.fx, true.fx), ("fy", est.fy, true.fy),
                           ("cx", est.cx, true.cx), ("cy", est.cy, true.cy)):
            s = cal.sigma.get(name, float("nan"))
            out[name] = {"error": a - b, "sigma": s, "error_sigmas": (a - b) / s if s else None}
        for k, name in enumerate(DISTORTION_NAMES[:len(est.D)]):
            tv = true.D[k] if k < len(true.D) else 0.0
            s = cal.sigma.get(name)
            out[name] = {"error": float(est.D[k] - tv), "sigma": s,
                         "error_sigmas": float(est.D[k] - tv) / s if s else None}
        return out

    if isinstance(result, StereoCalibration):
        R_err = rotation_angle(result.R @ truth.R.T)
        return {"left": cam_err(result.left, truth.left), "right": cam_err(result.right,
                                                                           truth.right),
                "baseline": {"error": result.baseline_m - truth.baseline,
                             "sigma": result.sigma_baseline_m,
                             "error_sigmas": (result.baseline_m - truth.baseline)
                             / result.sigma_baseline_m},
                "T_error_m": float(np.linalg.norm(result.T - truth.T)),
                "rotation_error_deg": float(np.degrees(R_err))}
    return {"camera": cam_err(result, truth.left)}


def _print_summary(result: StereoCalibration | MonoCalibration, views: CollectedViews,
                   errors: dict[str, Any] | None, timing: dict[str, float]) -> None:
    def line(s: str = "") -> None:
        print(s, file=sys.stderr)

    st = views.stats
    line(f"frames read {st.get('frames', 0)}, boards found {st.get('boards_found', 0)}, "
         f"views kept {views.all_kept}, used {len(views.pairs)}")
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
    line("time " + ", ".join(f"{k} {v:.2f}" + ("x" if k == "realtime_factor" else " s")
                             for k, v in timing.items()))


def run(args: argparse.Namespace) -> int:
    try:
        return _run(args)
    except CalibError as err:
        if args.json:  # stdout still carries one JSON object
            print(json.dumps({"error": str(err), "exit_code": err.exit_code,
                              "reasons": list(getattr(err, "reasons", ()) or [str(err)]),
                              "measures": getattr(err, "measures", {})}, default=float))
        raise


def _run(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    truth_path = _truth_path(args)
    truth_map: dict[str, Any] | None = None
    if truth_path is not None and (args.compare_truth or not _board_given(args)):
        # A synthetic bag's truth.yaml holds every frame's corners (MBs): read it once, and
        # only when it is used (the board when none is given, or --compare-truth).
        from calib_ros.io.truth import load_yaml_mapping
        truth_map = load_yaml_mapping(truth_path)
    truth_board = truth_map.get("board") if truth_map is not None else None
    if args.compare_truth and truth_path is None:
        raise InputError("--compare-truth needs a truth.yaml in or beside the bag")
    if args.left_name:
        check_camera_name(args.left_name)
        check_camera_name(args.right_name)
    sample = None
    if args.session is not None:
        from calib_ros.io.session import load_session

        session = load_session(args.session,
                               expect_target=_target(args, None) if _board_given(args) else None)
        target = session.target
        pairs = list(session.pairs)
        stats = dict(session.stats)
        source = dict(session.source)
        views = CollectedViews(tuple(pairs), stats, session.image_size_left,
                               session.image_size_right, 0.0, 0, None, len(pairs))
    else:
        target = _target(args, truth_board)
        views, source = _collect(args, target)
        sample = views.sample
    t_detect = time.perf_counter() - t0
    stereo = views.image_size_right is not None
    options = _options(args)
    refused: QualityGateError | None = None
    if args.method == "vanishing":
        return _report_vanishing(args, views, target)
    from calib_ros.calibration.calibrate import calibrate_mono, calibrate_stereo, gate_measures

    t1 = time.perf_counter()
    try:
        if target.name == "trihedral":
            result, views = _calibrate_trihedral(views, target, options, stereo)
        elif stereo:
            result: StereoCalibration | MonoCalibration = calibrate_stereo(
                [(a, b) for a, b in views.pairs if b is not None], target, options=options)
        else:
            result = calibrate_mono([a for a, _ in views.pairs], target, options=options)
    except QualityGateError as err:
        refused = err
        result = err.result  # type: ignore[assignment]
        if result is None:
            raise
    t_solve = time.perf_counter() - t1
    detections = ([[a for a, _ in views.pairs], [b for _, b in views.pairs if b is not None]]
                  if stereo else [[a for a, _ in views.pairs]])
    measures = refused.measures if refused else gate_measures(result, detections, target)
    errors = truth_errors(result, truth_map) if (truth_map is not None and
                                                 args.compare_truth) else None
    provenance = {"board": target.describe(), "model": options.model,
                  "views": len(views.pairs), "rms_px": round(result.rms_px, 5),
                  "source": source}
    report_dir = args.report or (args.out / "report" if args.out is not None else None)
    if report_dir is not None and not args.no_report and report_dir.exists() and (
            not report_dir.is_dir() or (any(report_dir.iterdir())
                                        and not (report_dir / "report.html").exists())):
        # Checked before anything is written: never YAML files without the report asked for.
        raise InputError(f"report folder {report_dir} exists and is not a calib_ros report; "
                         "choose another --report (or --no-report)")
    t2 = time.perf_counter()
    written: list[str] = []
    if args.save_session is not None:
        from calib_ros.io.session import Session, save_session

        save_session(args.save_session, Session(
            target=target, image_size_left=views.image_size_left,
            image_size_right=views.image_size_right, pairs=tuple(views.pairs), source=source,
            detector={"coarse_scale": 0.5}, stats=dict(views.stats),
            created=time.strftime("%Y-%m-%dT%H:%M:%S"), version=1))
        written.append(str(args.save_session))
    if args.out is not None and refused is None:
        if isinstance(result, StereoCalibration):
            written += [str(p) for p in write_calibration_dir(
                args.out, result, left_name=args.left_name, right_name=args.right_name,
                provenance=provenance)]
        else:
            _make_dir(args.out)
            written.append(str(write_camera_yaml(args.out / "camera.yaml",
                                                 result.camera_info(args.left_name),
                                                 provenance=provenance)))
        if target.name == "trihedral":
            written.append(str(_write_world_frame(args.out, result)))
    if report_dir is not None and not args.no_report:
        from calib_ros.io.report import write_report

        verdict = {"verdict": "refused" if refused else "accepted",
                   "reasons": list(refused.reasons) if refused else [], "measures": measures}
        summary = {"stats": views.stats, "truth_errors": errors, "version": __version__}
        written.append(str(write_report(report_dir, result, pairs=list(views.pairs),
                                        target=target, gate=verdict, summary=summary,
                                        sample_images=sample if stereo else None)))
    t_write = time.perf_counter() - t2
    timing = {"detect": t_detect, "solve": t_solve, "write": t_write,
              "total": time.perf_counter() - t0}
    if views.duration_s > 0:
        timing["realtime_factor"] = views.duration_s / timing["total"]
    if not args.json:
        _print_summary(result, views, errors, timing)
    _print_advice(detections, target, options)
    if refused is not None:
        print(f"error: {refused}", file=sys.stderr)
    else:
        for w in written:
            print(f"wrote {w}", file=sys.stderr)
    if args.json:
        out: dict[str, Any] = {}
        if isinstance(result, StereoCalibration):
            out["left"] = _camera_json(result.left)
            out["right"] = _camera_json(result.right)
            out["stereo"] = _stereo_json(result)
        else:
            out["camera"] = _camera_json(result)
        out.update({"views_used": len(views.pairs),
                    "views_rejected": {k: v for k, v in views.stats.items()
                                       if k.startswith(("dropped_", "skipped_"))},
                    "stats": views.stats, "measures": measures, "timing_s": timing,
                    "written": written})
        out.update(_uncertainty_json(result, detections, target, options))
        out["measure_limits"] = options.gate.limits(measures)
        if errors is not None:
            out["truth_errors"] = errors
        if target.name == "trihedral":  # the camera in the lab frame of the trihedral vertex
            cal = result.left if isinstance(result, StereoCalibration) else result
            R_cw = rotvec_to_matrix(cal.rvecs[0])
            out["world"] = {"frame": "trihedral vertex", "A_cam": R_cw.T.ravel().tolist(),
                            "r_cam": (-R_cw.T @ cal.tvecs[0]).tolist()}
        if refused is not None:
            out["error"] = str(refused)
            out["reasons"] = list(refused.reasons)
        print(json.dumps(out, default=float))
    return refused.exit_code if refused is not None else 0
