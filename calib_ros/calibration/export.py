"""What a calibration run leaves behind: files, JSON and errors against a truth.

The files are the camera YAML, world.yaml, the session and the report; the JSON is what
``calib-ros calibrate --json`` prints.

:func:`write_run` and :func:`run_json` take the :class:`~calib_ros.calibration.run.CalibrationRun`
that :mod:`calib_ros.calibration.api` returns; the CLI, the examples and Python users call them.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calib_ros import __version__
from calib_ros.calibration.run import Calibration, CalibrationRun
from calib_ros.core.camera import distortion_names
from calib_ros.core.errors import InputError
from calib_ros.core.results import MonoCalibration, StereoCalibration
from calib_ros.core.rotation import rotation_angle, rotvec_to_matrix

# --------------------------------------------------------------------------- truth


def truth_errors(result: Calibration, truth_mapping: Mapping[str, Any]) -> dict[str, Any]:
    """Errors of a result against a synthetic bag's truth.yaml (value and in sigmas)."""
    from calib_ros.io.truth import truth_from_mapping

    # the cameras and the stereo pose are all it needs: a header without the per-frame
    # list (io.truth.load_truth_header) will do
    truth = truth_from_mapping({"frames": [], **truth_mapping})

    def cam_err(cal: MonoCalibration, true: Any) -> dict[str, Any]:
        est = cal.camera
        out: dict[str, Any] = {}
        for name, a, b in (("fx", est.fx, true.fx), ("fy", est.fy, true.fy),
                           ("cx", est.cx, true.cx), ("cy", est.cy, true.cy)):
            s = cal.sigma.get(name, float("nan"))
            out[name] = {"error": a - b, "sigma": s, "error_sigmas": (a - b) / s if s else None}
        for k, name in enumerate(distortion_names(est.distortion_model)):
            tv = true.D[k] if k < len(true.D) else 0.0
            sd = cal.sigma.get(name)
            out[name] = {"error": float(est.D[k] - tv), "sigma": sd,
                         "error_sigmas": float(est.D[k] - tv) / sd if sd else None}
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
    """Refuse output paths that cannot work, before anything is written.

    Refused: a missing session folder, a session path that is not a regular file, an
    output that is not a folder; with ``create`` (just before the first file is written)
    also a report folder that cannot be created or written. Without ``create`` nothing is
    made, so it can run before a long run.

    Args:
        out: the calibration folder.
        report: the report folder.
        save_session: the session JSON path.
        create: also check (and create) the report folder.

    Raises:
        InputError: a path that cannot work (the message names the argument).
    """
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
        left_name: ``camera_name`` of the left (or only) camera in the YAML files.
        right_name: ``camera_name`` of the right camera.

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
                      **({"model_choice": run.model_choice.reason}
                         if run.model_choice is not None else {}),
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
                   "model_choice": (run.model_choice.to_json()
                                    if run.model_choice is not None else None),
                   "timing_s": {k: round(v, 3) for k, v in run.timing_s.items()},
                   "version": __version__}
        files, images = _view_files(run)
        sample = _stereo_sample(views.sample) if run.stereo else None
        written.append(Path(write_report(report, result, pairs=list(views.pairs),
                                         target=target, gate=verdict, summary=summary,
                                         sample_images=sample,
                                         view_files=files, view_images=images,
                                         cross_validation=run.cross_validation)))
    return written


def _stereo_sample(sample: tuple[NDArray[np.uint8], NDArray[np.uint8] | None] | None
                   ) -> tuple[NDArray[np.uint8], NDArray[np.uint8]] | None:
    """The sample pair of a stereo input (None unless both images are there)."""
    if sample is None or sample[1] is None:
        return None
    return sample[0], sample[1]


def _view_files(run: CalibrationRun) -> tuple[list[tuple[str, str | None]] | None, Any]:
    """Image inputs: each view's (left, right) file names and a reader of its images.

    The reader gives the report's thumbnails; (None, None) for bags and sessions.
    """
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
    """Write ``world.yaml``: the trihedral vertex frame seen from the (left) camera.

    x_left = R x_world + t; ``calib-ros track --world`` and the tracker node read it.
    """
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
    if run.model_choice is not None:
        out["model_choice"] = run.model_choice.to_json()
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
    "camera_json",
    "check_outputs",
    "gate_state",
    "make_dir",
    "run_json",
    "truth_errors",
    "uncertainty_json",
    "write_run",
    "write_world_frame",
]
