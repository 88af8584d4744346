"""``calib-ros track``: track rigid bodies through a stereo bag; ``calib-ros synth tracking``.

``track`` runs :class:`calib_ros.tracking.tracker.Tracker` (the pipeline the tracker node uses)
over every stereo pair of a bag, then estimates the kinematics of each body over its
whole pose history (``core.kinematics.estimate_trajectory``: ``centered`` by default,
the best offline estimate; ``causal`` reproduces the live node), and writes:

- ``--out FILE.mcap``: geometry_msgs/PoseStamped ``/tracker/<body>/pose``,
  PoseWithCovarianceStamped ``/tracker/<body>/pose_cov``, TwistStamped
  ``/tracker/<body>/twist`` and AccelStamped ``/tracker/<body>/accel`` (header stamp =
  image stamp, frame_id = the world frame). A path ending in ``.mcap`` is one MCAP file
  (Foxglove opens it); any other path becomes a rosbag2 folder.
- ``--csv FILE_OR_DIR``: one CSV per body (columns in :data:`CSV_COLUMNS`); a ``.csv`` path
  names the file of a single body, or ``<stem>_<body>.csv`` beside it for several.
- ``--json``: a summary on stdout; with a tracking ``truth.yaml`` in the bag folder, the
  errors against the truth.

Exit codes: 0 success, 1 bad input (calibration not matching the images, invalid
bodies, no synchronized pairs, missing topics).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from calib_ros.core.errors import BagError, DegenerateGeometryError, InputError
from calib_ros.core.rotation import matrix_to_gibbs
from calib_ros.tracking.bodies import Body
from calib_ros.tracking.kinematics import MODES, KinematicsTrajectory, estimate_trajectory
from calib_ros.tracking.tracker import (
    FrameResult,
    MonocularTracker,
    Tracker,
    TrackerOptions,
    load_bodies,
    load_stereo_calibration,
    load_world_frame,
)

DEFAULT_LEFT_TOPIC = "/stereo/left/image_raw"
DEFAULT_RIGHT_TOPIC = "/stereo/right/image_raw"

#: Columns of the per-body CSV (world frame; SI units; empty where unknown, never NaN).
CSV_COLUMNS = ("stamp_ns", "t_s", "status", "x_m", "y_m", "z_m", "qx", "qy", "qz", "qw",
               "gibbs_1", "gibbs_2", "gibbs_3", "vx_mps", "vy_mps", "vz_mps",
               "ax_mps2", "ay_mps2", "az_mps2", "wx_radps", "wy_radps", "wz_radps",
               "alphax_radps2", "alphay_radps2", "alphaz_radps2", "sigma_x_m", "sigma_y_m",
               "sigma_z_m")


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``calib-ros track``."""
    p.add_argument("--bag", type=Path, required=True, help="rosbag2 folder or bare .mcap")
    p.add_argument("--calibration", type=Path, required=True,
                   help="folder with left.yaml, right.yaml, stereo.yaml")
    p.add_argument("--bodies", type=Path, required=True, help="bodies YAML (config/bodies.yaml)")
    p.add_argument("--out", type=Path, help="output MCAP file (FILE.mcap) or bag folder")
    p.add_argument("--csv", type=Path, help="CSV file (one body) or folder (one CSV per body)")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    p.add_argument("--mode", choices=MODES, default="centered",
                   help="kinematics: centered (offline, default) or causal (as live)")
    p.add_argument("--window-s", type=float, default=0.25, help="kinematics window (s)")
    p.add_argument("--degree", type=int, choices=(2, 3), default=2,
                   help="local polynomial degree")
    p.add_argument("--world", type=Path,
                   help="world frame YAML (frame_id, t, R or rvec: the world's pose in the "
                        "left camera); default: the left optical frame")
    p.add_argument("--sigma-px", type=float, help="pixel noise (default: estimated online)")
    p.add_argument("--single-camera", action="store_true",
                   help="use the left camera only (fiducial bodies by PnP; flagged, depth "
                   "much less certain)")
    p.add_argument("--left-topic", default=DEFAULT_LEFT_TOPIC)
    p.add_argument("--right-topic", default=DEFAULT_RIGHT_TOPIC)
    p.add_argument("--slop-ms", type=float, help="stereo pairing tolerance (default half a frame)")
    p.add_argument("--force", action="store_true", help="replace existing outputs")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")


# ----------------------------------------------------------------------------- running


def _frames(args: argparse.Namespace) -> tuple[Iterator[Any], Any]:
    from calib_ros.io.bags import open_bag, read_stereo

    info = open_bag(args.bag)
    missing = [t for t in (args.left_topic, args.right_topic) if t not in info.topics]
    if missing:
        raise BagError(f"{args.bag} has no topic {', '.join(missing)}; its image topics are "
                       f"{info.image_topics}; pass --left-topic/--right-topic")
    slop = None if args.slop_ms is None else int(args.slop_ms * 1e6)
    stream = read_stereo(args.bag, left_topic=args.left_topic, right_topic=args.right_topic,
                         slop_ns=slop)
    total = info.topics[args.left_topic].count
    return stream, total


def track_bag(args: argparse.Namespace, bodies: tuple[Body, ...]) -> tuple[list[FrameResult],
                                                                         Tracker]:
    """Run the tracker over the bag's stereo pairs."""
    left, right, R, T = load_stereo_calibration(args.calibration)
    world = load_world_frame(args.world) if args.world else None
    options = TrackerOptions(sigma_px=args.sigma_px, window_s=args.window_s,
                             degree=args.degree, mode="causal", world=world)
    if args.single_camera:
        if args.sigma_px is None:  # no stereo residuals to estimate it from
            options = replace(options, sigma_px=options.initial_sigma_px)
        tracker: Tracker = MonocularTracker(left, bodies, options=options)
    else:
        tracker = Tracker(left, right, R, T, bodies, options=options)
    stream, total = _frames(args)
    results: list[FrameResult] = []
    with tqdm(total=total, unit="pair", desc="tracking", file=sys.stderr,
              disable=args.no_progress) as bar:
        for frame in stream:
            results.append(tracker.process(frame.stamp_ns, frame.left.grey(), frame.right.grey()))
            bar.update(1)
    if not results:
        st = stream.stats
        raise BagError(f"no stereo pair in {args.bag}: no left and right stamps within the "
                       f"pairing tolerance of {stream.slop_ns / 1e6:.1f} ms "
                       f"({st}); check that the cameras are synchronized or pass --slop-ms")
    return results, tracker


def _trajectories(results: list[FrameResult], bodies: tuple[Body, ...], *, mode: str,
                  window_s: float, degree: int) -> dict[str, KinematicsTrajectory | None]:
    out: dict[str, KinematicsTrajectory | None] = {}
    for k, b in enumerate(bodies):
        tracked = [r for r in results if r.bodies[k].tracked]
        if len(tracked) < degree + 2:
            out[b.name] = None
            continue
        stamps = np.array([r.stamp_ns for r in tracked], np.int64)
        Rs = np.array([r.bodies[k].R_world_body for r in tracked])
        ts = np.array([r.bodies[k].t_world_body for r in tracked])
        out[b.name] = estimate_trajectory(stamps, Rs, ts, window_s=window_s, degree=degree,
                                          mode=mode)
    return out


# ----------------------------------------------------------------------------- outputs


def _time_msg(types: Any, stamp_ns: int) -> Any:
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)


def _messages(results: list[FrameResult], bodies: tuple[Body, ...],
              traj: dict[str, KinematicsTrajectory | None], frame_id: str) -> Iterator[Any]:
    from calib_ros.io.bags import RawMessage, jazzy_typestore

    store = jazzy_typestore()
    ty = store.types
    Header, Pose = ty["std_msgs/msg/Header"], ty["geometry_msgs/msg/Pose"]
    Point, Quat = ty["geometry_msgs/msg/Point"], ty["geometry_msgs/msg/Quaternion"]
    Vec = ty["geometry_msgs/msg/Vector3"]
    kin_at: dict[tuple[str, int], int] = {}
    for name, tr in traj.items():
        if tr is not None:
            for i, s in enumerate(tr.stamps_ns):
                kin_at[(name, int(s))] = i

    def ser(msg: Any, msgtype: str, topic: str, stamp: int) -> RawMessage:
        return RawMessage(topic, msgtype, stamp, bytes(store.serialize_cdr(msg, msgtype)))

    for r in results:
        header = Header(stamp=_time_msg(ty, r.stamp_ns), frame_id=frame_id)
        for b, br in zip(bodies, r.bodies, strict=True):
            if not br.tracked:
                continue
            base = f"/tracker/{b.name}"
            t, q = br.t_world_body, br.quaternion
            pose = Pose(position=Point(x=float(t[0]), y=float(t[1]), z=float(t[2])),
                        orientation=Quat(x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                         w=float(q[3])))
            yield ser(ty["geometry_msgs/msg/PoseStamped"](header=header, pose=pose),
                      "geometry_msgs/msg/PoseStamped", f"{base}/pose", r.stamp_ns)
            pwc = ty["geometry_msgs/msg/PoseWithCovariance"](
                pose=pose, covariance=np.asarray(br.covariance, float).ravel())
            yield ser(ty["geometry_msgs/msg/PoseWithCovarianceStamped"](header=header, pose=pwc),
                      "geometry_msgs/msg/PoseWithCovarianceStamped", f"{base}/pose_cov",
                      r.stamp_ns)
            i = kin_at.get((b.name, r.stamp_ns))
            tr = traj.get(b.name)
            if i is None or tr is None:
                continue

            def v3(a: Any) -> Any:
                return Vec(x=float(a[0]), y=float(a[1]), z=float(a[2]))

            twist = ty["geometry_msgs/msg/Twist"](linear=v3(tr.velocities[i]),
                                                  angular=v3(tr.angular_velocities[i]))
            yield ser(ty["geometry_msgs/msg/TwistStamped"](header=header, twist=twist),
                      "geometry_msgs/msg/TwistStamped", f"{base}/twist", r.stamp_ns)
            accel = ty["geometry_msgs/msg/Accel"](linear=v3(tr.accelerations[i]),
                                                  angular=v3(tr.angular_accelerations[i]))
            yield ser(ty["geometry_msgs/msg/AccelStamped"](header=header, accel=accel),
                      "geometry_msgs/msg/AccelStamped", f"{base}/accel", r.stamp_ns)


def write_mcap(out: Path, results: list[FrameResult], bodies: tuple[Body, ...],
               traj: dict[str, KinematicsTrajectory | None], frame_id: str, *,
               overwrite: bool) -> Path:
    """Write the messages: one bare MCAP file for ``*.mcap``, else a rosbag2 folder."""
    from calib_ros.io.bags import write_messages_bag

    msgs = _messages(results, bodies, traj, frame_id)
    if out.suffix != ".mcap":
        return write_messages_bag(out, msgs, overwrite=overwrite)
    if out.exists() and not overwrite:
        raise InputError(f"{out} exists; pass --force to replace it")
    if not out.parent.is_dir():
        raise InputError(f"the folder of {out} does not exist; create it or choose another --out")
    try:
        # In the destination folder: the final move is a same-file-system atomic rename.
        with tempfile.TemporaryDirectory(dir=out.parent) as tmp:
            folder = write_messages_bag(Path(tmp) / out.stem, msgs)
            os.replace(folder / f"{out.stem}.mcap", out)
    except OSError as err:
        raise InputError(f"cannot write {out}: {err.strerror}; choose another --out") from None
    return out


def _fmt(v: float) -> str:
    return repr(float(v)) if np.isfinite(v) else ""


def _csv_paths(target: Path, bodies: tuple[Body, ...]) -> dict[str, Path]:
    if target.suffix == ".csv":
        if len(bodies) == 1:
            return {bodies[0].name: target}
        return {b.name: target.with_name(f"{target.stem}_{b.name}.csv") for b in bodies}
    try:
        target.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise InputError(f"cannot create the CSV folder {target}: {err.strerror}; choose "
                         "another --csv (a FILE.csv or a folder)") from None
    return {b.name: target / f"{b.name}.csv" for b in bodies}


def write_csvs(target: Path, results: list[FrameResult], bodies: tuple[Body, ...],
               traj: dict[str, KinematicsTrajectory | None]) -> list[Path]:
    """One CSV per body, one row per frame (see :data:`CSV_COLUMNS`)."""
    from calib_ros.io.atomic import atomic_write_text

    paths = _csv_paths(target, bodies)
    t0 = results[0].stamp_ns
    written = []
    for k, b in enumerate(bodies):
        tr = traj.get(b.name)
        at = {int(s): i for i, s in enumerate(tr.stamps_ns)} if tr is not None else {}
        lines: list[list[str]] = [list(CSV_COLUMNS)]
        for r in results:
            br = r.bodies[k]
            row = [str(r.stamp_ns), _fmt((r.stamp_ns - t0) * 1e-9), br.status]
            if br.tracked:
                q = br.quaternion
                try:
                    g = [_fmt(v) for v in matrix_to_gibbs(br.R_world_body)]
                except DegenerateGeometryError:
                    g = ["", "", ""]  # Gibbs parameters are singular at 180 degrees
                row += [_fmt(v) for v in br.t_world_body] + [_fmt(v) for v in q] + g
            else:
                row += [""] * 10
            i = at.get(r.stamp_ns)
            if i is not None and tr is not None:
                for arr in (tr.velocities, tr.accelerations, tr.angular_velocities,
                            tr.angular_accelerations):
                    row += [_fmt(v) for v in arr[i]]
            else:
                row += [""] * 12
            sig = br.position_sigma_m
            row += [_fmt(v) for v in sig] if sig is not None else ["", "", ""]
            lines.append(row)
        import io

        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerows(lines)
        atomic_write_text(paths[b.name], buf.getvalue())
        written.append(paths[b.name])
    return written


# ----------------------------------------------------------------------------- summary


def _rmse(e: np.ndarray) -> float | None:
    return float(np.sqrt(np.mean(np.sum(e**2, axis=1)))) if len(e) else None


def truth_errors(bag: Path, results: list[FrameResult], bodies: tuple[Body, ...],
                 traj: dict[str, KinematicsTrajectory | None]) -> dict[str, dict[str, Any]]:
    """Per body RMS errors against a tracking truth.yaml in the bag folder ({} if none)."""
    from calib_ros.core.rotation import rotation_angle
    from calib_ros.io.yaml_util import load_yaml_file
    from calib_ros.synth.tracking import TRUTH_KIND, tracking_truth_from_mapping

    folder = bag if bag.is_dir() else bag.parent
    path = folder / "truth.yaml"
    if not path.is_file():
        return {}
    data = load_yaml_file(path)
    if not isinstance(data, dict) or data.get("kind") != TRUTH_KIND:
        return {}
    truth = tracking_truth_from_mapping(data, source=str(path))
    index = {int(s): i for i, s in enumerate(truth.stamps_ns)}
    out: dict[str, dict[str, Any]] = {}
    for k, b in enumerate(bodies):
        st = truth.states.get(b.name)
        if st is None:
            continue
        pos, rot, z = [], [], []
        for r in results:
            br, i = r.bodies[k], index.get(r.stamp_ns)
            if not br.tracked or i is None:
                continue
            e = br.t_world_body - st["position"][i]
            pos.append(e)
            z.append(e / br.position_sigma_m)
            rot.append(rotation_angle(br.R_world_body @ st["R"][i].T))
        d: dict[str, Any] = {"position_rmse_m": _rmse(np.array(pos).reshape(-1, 3)),
                             "rotation_rmse_deg": float(np.degrees(np.sqrt(np.mean(
                                 np.square(rot))))) if rot else None,
                             "position_error_over_sigma_rms": np.sqrt(np.mean(
                                 np.square(z), axis=0)).tolist() if z else None}
        tr = traj.get(b.name)
        rows = ([(j, index.get(int(s))) for j, s in enumerate(tr.stamps_ns)]
                if tr is not None else [])
        rows = [(j, i) for j, i in rows if i is not None]
        for key, est, true in (("velocity_rmse_mps", "velocities", "velocity"),
                               ("angular_velocity_rmse_radps", "angular_velocities",
                                "angular_velocity"),
                               ("accel_rmse_mps2", "accelerations", "acceleration"),
                               ("angular_accel_rmse_radps2", "angular_accelerations",
                                "angular_acceleration")):
            if tr is None or not rows:
                d[key] = None
                continue
            e = np.array([getattr(tr, est)[j] - st[true][i] for j, i in rows])
            d[key] = _rmse(e)
        out[b.name] = d
    return out


def _check_out_early(args: argparse.Namespace) -> None:
    """Refuse an existing --out (without --force) or a missing folder before tracking."""
    out = args.out
    if out is None:
        return
    if out.exists() and not args.force:
        raise InputError(f"{out} exists; pass --force to replace it")
    if out.suffix == ".mcap" and not out.parent.is_dir():
        raise InputError(f"the folder of {out} does not exist; create it or choose another --out")


def run(args: argparse.Namespace) -> int:
    """Track, write the outputs, print the summary."""
    t_start = time.perf_counter()
    bodies = load_bodies(args.bodies)
    _check_out_early(args)
    results, tracker = track_bag(args, bodies)
    traj = _trajectories(results, bodies, mode=args.mode, window_s=args.window_s,
                         degree=args.degree)
    files: list[str] = []
    if args.out is not None:
        files.append(str(write_mcap(args.out, results, bodies, traj, tracker.frame_id,
                                    overwrite=args.force)))
    if args.csv is not None:
        files += [str(p) for p in write_csvs(args.csv, results, bodies, traj)]
    errors = truth_errors(args.bag, results, bodies, traj)
    summary: dict[str, Any] = {
        "bag": str(args.bag), "frames": len(results), "frame_id": tracker.frame_id,
        "mode": args.mode, "window_s": args.window_s, "sigma_px": tracker.sigma_px,
        "outputs": files, "bodies": {}}
    timing = np.array([[r.timings.detection_ms, r.timings.matching_ms,
                        r.timings.triangulation_ms, r.timings.fitting_ms,
                        r.timings.kinematics_ms] for r in results])
    summary["median_ms"] = dict(zip(("detection", "matching", "triangulation", "fitting",
                                     "kinematics"), np.median(timing, axis=0).tolist(),
                                    strict=True))
    for k, b in enumerate(bodies):
        lost = [r.bodies[k].reason for r in results if not r.bodies[k].tracked]
        tr = traj.get(b.name)
        d: dict[str, Any] = {"frames": len(results),
                             "tracked": sum(r.bodies[k].tracked for r in results),
                             "with_kinematics": 0 if tr is None else len(tr.stamps_ns),
                             "points_rejected": sum(len(r.bodies[k].rejected_ids)
                                                    for r in results)}
        if lost:
            d["first_lost_reason"] = lost[0]
        d.update(errors.get(b.name, {}))
        summary["bodies"][b.name] = d
    summary["cameras"] = "single" if args.single_camera else "stereo"
    summary["seconds"] = time.perf_counter() - t_start
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        for name, d in summary["bodies"].items():
            line = f"{name}: tracked {d['tracked']}/{d['frames']} frames"
            if d.get("position_rmse_m") is not None:
                line += (f", position RMSE {1e3 * d['position_rmse_m']:.2f} mm, rotation "
                         f"{d['rotation_rmse_deg']:.3f} deg")
            print(line)
        for f in files:
            print(f"wrote {f}")
    return 0


# ----------------------------------------------------------------------------- synth tracking


def add_synth_arguments(sub: Any) -> None:
    """``calib-ros synth tracking`` (registered by ``calib_ros.cli.synth``)."""
    from calib_ros.synth.tracking import MARKER_KINDS

    p = sub.add_parser("tracking", help="rigid bodies with markers on analytic trajectories",
                       description="Render a stereo tracking bag with truth.yaml, the rig's "
                                   "calibration files and bodies.yaml.")
    p.add_argument("--out", type=Path, required=True, help="bag folder to create")
    p.add_argument("--markers", choices=MARKER_KINDS, default="aruco")
    p.add_argument("--frames", type=int, default=60, help="stereo frames (default 60)")
    p.add_argument("--rate", type=float, default=30.0, help="frame rate in Hz (default 30)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--bodies", type=int, default=2, choices=(1, 2, 3, 4),
                   help="number of bodies (default 2: a pendulum and a helix)")
    p.add_argument("--noise", type=float, default=1.5, help="image noise sigma (grey levels)")
    p.add_argument("--blur", type=float, default=0.6, help="defocus blur sigma (px)")
    p.add_argument("--force", action="store_true", help="replace an existing --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")


def calibration_files(rig: Any) -> dict[str, str]:
    """left.yaml, right.yaml, stereo.yaml of a synthetic rig, as the calibrator writes them."""
    from calib_ros.core.results import MonoCalibration, StereoCalibration
    from calib_ros.core.stereo import rectify
    from calib_ros.io.camera_yaml import camera_info_to_yaml, stereo_to_yaml

    rect = rectify(rig.left, rig.right, rig.R, rig.T)

    def mono(cam: Any) -> MonoCalibration:
        return MonoCalibration(cam, 0.0, {}, np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)),
                               init_method="synthetic ground truth")

    stereo = StereoCalibration(mono(rig.left), mono(rig.right), rig.R, rig.T, 0.0, 0.0,
                               np.zeros(3), np.zeros(3), rect.R1, rect.R2, rect.P1, rect.P2,
                               0.0, 0.0)
    prov = {"source": "synthetic ground truth (calib-ros synth tracking)"}
    return {"left.yaml": camera_info_to_yaml(stereo.camera_info("left"), provenance=prov),
            "right.yaml": camera_info_to_yaml(stereo.camera_info("right"), provenance=prov),
            "stereo.yaml": stereo_to_yaml(stereo, provenance=prov)}


def run_synth(args: argparse.Namespace) -> int:
    """Render the tracking bag; prints a one-line summary on stdout."""
    import yaml

    from calib_ros.io.bags import write_image_bag
    from calib_ros.synth.render import RenderOptions
    from calib_ros.synth.tracking import tracking_scene
    from calib_ros.tracking.bodies import bodies_to_mapping

    if args.out.exists() and not args.force:
        raise InputError(f"{args.out} exists; pass --force to replace it")
    options = RenderOptions(noise_sigma=args.noise, blur_sigma_px=args.blur, vignetting=0.12)
    scene = tracking_scene(markers=args.markers, n_frames=args.frames, rate_hz=args.rate,
                           seed=args.seed, n_bodies=args.bodies, options=options)
    extra = {"truth.yaml": yaml.safe_dump(scene.truth_mapping(), sort_keys=False,
                                          default_flow_style=None, width=100),
             "bodies.yaml": "# bodies of `calib-ros synth tracking` (see config/bodies.yaml)\n"
             + yaml.safe_dump(bodies_to_mapping(scene.bodies), sort_keys=False,
                              default_flow_style=None, width=100),
             **calibration_files(scene.rig)}
    t0 = time.perf_counter()
    with tqdm(total=len(scene), unit="pair", desc=f"rendering {args.out.name}",
              file=sys.stderr, disable=args.no_progress) as bar:
        def records() -> Iterator[Any]:
            for k, rec in enumerate(scene.records()):
                if k % 2:
                    bar.update(1)
                yield rec

        write_image_bag(args.out, records(), extra_files=extra, overwrite=args.force)
    size = sum(p.stat().st_size for p in args.out.iterdir())
    print(f"wrote {args.out}: {len(scene)} stereo frames, {len(scene.bodies)} bodies with "
          f"{args.markers} markers, {size / 1e6:.2f} MB in {time.perf_counter() - t0:.1f} s")
    return 0


__all__ = ["CSV_COLUMNS", "add_arguments", "add_synth_arguments", "calibration_files", "run",
           "run_synth", "track_bag", "truth_errors", "write_csvs", "write_mcap"]
