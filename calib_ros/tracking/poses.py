"""Pose files of a tracking run: per-body CSV for dynamics codes, and an MCAP of messages.

CSV (:func:`write_poses_csv`): one file per body, one row per stereo frame, SI units,
world frame unless a column says ``body``; empty where unknown (never NaN). Columns
(:data:`CSV_COLUMNS`, documented one by one in the README):

- ``stamp_ns``, ``t_s`` (since the first frame), ``status`` (``tracked``/``lost`` this frame);
- the smoothed pose and its derivatives, all from the same local fit
  (:mod:`calib_ros.tracking.export`): ``x_m y_m z_m`` (origin), ``e0 e1 e2 e3`` (Euler
  parameters, scalar first, sign-continuous), ``e*_dot``, ``e*_ddot``; ``vx_mps..``,
  ``ax_mps2..`` (origin); ``wx_radps..`` / ``wbx_radps..`` (angular velocity, world / body);
  ``alphax_radps2..`` / ``alphabx_radps2..``; ``px_m..`` (the chosen point), ``pvx_mps..`` /
  ``pvbx_mps..`` and ``pax_mps2..`` / ``pabx_mps2..`` (its velocity and acceleration, world /
  body); ``gx gy gz`` (gravity direction); ``sigma_*`` (their standard deviations);
- the raw per-frame fit: ``raw_x_m..``, ``raw_qx.. raw_qw`` (sign-continuous), ``raw_sigma_*``.

MCAP (:func:`write_poses_mcap`), per body, header stamp = image stamp, frame_id = world:
PoseStamped ``/tracker/<body>/pose`` and PoseWithCovarianceStamped ``.../pose_cov`` (the
raw fit), PoseStamped ``.../pose_smoothed``, TwistStamped ``.../twist`` and AccelStamped
``.../accel`` (of the body origin, world frame), TwistWithCovarianceStamped
``.../twist_cov`` and AccelWithCovarianceStamped ``.../accel_cov`` (the same with the fit's
variances on the diagonal; covariance[0] = -1 where unknown, the ROS convention).
"""

from __future__ import annotations

import csv
import io
import os
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calib_ros.core.errors import InputError
from calib_ros.tracking.api import BodyTrack, TrackRun
from calib_ros.tracking.export import rate_covariance

FloatArray = NDArray[np.float64]


def _xyz(prefix: str, unit: str) -> tuple[str, ...]:
    return tuple(f"{prefix}{a}{unit}" for a in "xyz")


def _sig(cols: tuple[str, ...]) -> tuple[str, ...]:
    return tuple(f"sigma_{c}" for c in cols)


_POS = _xyz("", "_m")
_V, _A = _xyz("v", "_mps"), _xyz("a", "_mps2")
_W, _WB = _xyz("w", "_radps"), _xyz("wb", "_radps")
_AL, _ALB = _xyz("alpha", "_radps2"), _xyz("alphab", "_radps2")
_P = _xyz("p", "_m")
_PV, _PVB = _xyz("pv", "_mps"), _xyz("pvb", "_mps")
_PA, _PAB = _xyz("pa", "_mps2"), _xyz("pab", "_mps2")
_E = ("e0", "e1", "e2", "e3")
_ROT = ("rx_rad", "ry_rad", "rz_rad")

#: Columns of the per-body CSV (see the module docstring and the README).
CSV_COLUMNS: tuple[str, ...] = (
    "stamp_ns", "t_s", "status", *_POS, *_E, *(f"{e}_dot" for e in _E),
    *(f"{e}_ddot" for e in _E), *_V, *_A, *_W, *_WB, *_AL, *_ALB, *_P, *_PV, *_PVB, *_PA,
    *_PAB, "gx", "gy", "gz", *_sig(_POS), *_sig(_ROT), *_sig(_V), *_sig(_A), *_sig(_W),
    *_sig(_AL), *_sig(_PV), *_sig(_PA), *(f"raw_{c}" for c in _POS),
    "raw_qx", "raw_qy", "raw_qz", "raw_qw", *(f"raw_sigma_{c}" for c in _POS))

_N_SMOOTH = CSV_COLUMNS.index("raw_x_m") - 3  # columns from x_m to the last sigma


def _fmt(v: float) -> str:
    return repr(float(v)) if np.isfinite(v) else ""


def _csv_paths(target: Path, names: Sequence[str]) -> dict[str, Path]:
    if target.suffix == ".csv":
        if len(names) == 1:
            return {names[0]: target}
        return {n: target.with_name(f"{target.stem}_{n}.csv") for n in names}
    try:
        target.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise InputError(f"cannot create the CSV folder {target}: {err.strerror}; choose "
                         "another CSV target (a FILE.csv or a folder)") from None
    return {n: target / f"{n}.csv" for n in names}


def _continuous(quats: list[FloatArray | None]) -> list[FloatArray | None]:
    """The quaternions with each sign chosen nearest the previous one (None kept)."""
    out: list[FloatArray | None] = []
    prev: FloatArray | None = None
    for q in quats:
        if q is not None:
            if prev is not None and q @ prev < 0:
                q = -q
            prev = q
        out.append(q)
    return out


def _smoothed_rows(track: BodyTrack) -> dict[int, list[str]]:
    """Map each stamp to its formatted smoothed columns (x_m .. the last sigma)."""
    ex = track.export
    if ex is None:
        return {}
    s = ex.sigmas
    g = np.full(3, np.nan) if ex.gravity is None else ex.gravity
    blocks = [ex.positions, ex.euler, ex.euler_rates, ex.euler_accelerations, ex.velocities,
              ex.accelerations, ex.angular_velocities, ex.angular_velocities_body,
              ex.angular_accelerations, ex.angular_accelerations_body, ex.point_positions,
              ex.point_velocities, ex.point_velocities_body, ex.point_accelerations,
              ex.point_accelerations_body, np.tile(g, (len(ex), 1)),
              s["position"], s["rotation"], s["velocity"], s["acceleration"],
              s["angular_velocity"], s["angular_acceleration"], s["point_velocity"],
              s["point_acceleration"]]
    table = np.concatenate(blocks, axis=1)
    return {int(st): [_fmt(v) for v in row] for st, row in zip(ex.stamps_ns, table,
                                                                  strict=True)}


def write_poses_csv(target: Path | str, run: TrackRun) -> list[Path]:
    """Write one CSV per body (:data:`CSV_COLUMNS`).

    A ``.csv`` path names the file of a single body, or ``<stem>_<body>.csv`` beside it
    for several; any other path is a folder.

    Args:
        target: the ``.csv`` file or the folder.
        run: the tracking run.

    Returns:
        The files written, in body order.

    Raises:
        InputError: the folder cannot be created or a file cannot be written.
    """
    from calib_ros.io.atomic import atomic_write_text

    paths = _csv_paths(Path(target), [t.name for t in run.tracks])
    t0 = run.frames[0].stamp_ns
    written = []
    empty = [""] * _N_SMOOTH
    for k, track in enumerate(run.tracks):
        smooth = _smoothed_rows(track)
        quats = _continuous([r.bodies[k].quaternion for r in run.frames])
        lines: list[list[str]] = [list(CSV_COLUMNS)]
        for r, q in zip(run.frames, quats, strict=True):
            br = r.bodies[k]
            row = [str(r.stamp_ns), _fmt((r.stamp_ns - t0) * 1e-9), br.status]
            row += smooth.get(r.stamp_ns, empty)
            if br.tracked and q is not None:
                t, sigma = br.t_world_body, br.position_sigma_m
                if t is None or sigma is None:
                    raise InputError(f"frame {r.stamp_ns}: body {br.name!r} is tracked but "
                                     "has no pose")
                row += [_fmt(v) for v in t] + [_fmt(v) for v in q]
                row += [_fmt(v) for v in sigma]
            else:
                row += [""] * 10
            lines.append(row)
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerows(lines)
        atomic_write_text(paths[track.name], buf.getvalue())
        written.append(paths[track.name])
    return written


# ----------------------------------------------------------------------------- MCAP


def _time_msg(types: Any, stamp_ns: int) -> Any:
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)


def _messages(run: TrackRun) -> Iterator[Any]:
    from calib_ros.io.bags import RawMessage, jazzy_typestore

    store = jazzy_typestore()
    ty = store.types
    Header, Pose = ty["std_msgs/msg/Header"], ty["geometry_msgs/msg/Pose"]
    Point, Quat = ty["geometry_msgs/msg/Point"], ty["geometry_msgs/msg/Quaternion"]
    Vec = ty["geometry_msgs/msg/Vector3"]
    kin_at: dict[tuple[int, int], int] = {}
    for k, body_track in enumerate(run.tracks):
        if body_track.trajectory is not None:
            for j, s in enumerate(body_track.trajectory.stamps_ns):
                kin_at[(k, int(s))] = j
    quats = [_continuous([r.bodies[k].quaternion for r in run.frames])
             for k in range(len(run.tracks))]

    def ser(msg: Any, msgtype: str, topic: str, stamp: int) -> RawMessage:
        return RawMessage(topic, msgtype, stamp, bytes(store.serialize_cdr(msg, msgtype)))

    def v3(a: Any) -> Any:
        return Vec(x=float(a[0]), y=float(a[1]), z=float(a[2]))

    def pose_msg(t: FloatArray, q: FloatArray) -> Any:
        return Pose(position=Point(x=float(t[0]), y=float(t[1]), z=float(t[2])),
                    orientation=Quat(x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                     w=float(q[3])))

    for f, r in enumerate(run.frames):
        header = Header(stamp=_time_msg(ty, r.stamp_ns), frame_id=run.frame_id)
        for k, (track, br) in enumerate(zip(run.tracks, r.bodies, strict=True)):
            base = f"/tracker/{track.name}"
            q = quats[k][f]
            if br.tracked and q is not None:
                if br.t_world_body is None:
                    raise InputError(f"frame {r.stamp_ns}: body {br.name!r} is tracked but "
                                     "has no pose")
                pose = pose_msg(br.t_world_body, q)
                yield ser(ty["geometry_msgs/msg/PoseStamped"](header=header, pose=pose),
                          "geometry_msgs/msg/PoseStamped", f"{base}/pose", r.stamp_ns)
                pwc = ty["geometry_msgs/msg/PoseWithCovariance"](
                    pose=pose, covariance=np.asarray(br.covariance, float).ravel())
                yield ser(ty["geometry_msgs/msg/PoseWithCovarianceStamped"](
                    header=header, pose=pwc), "geometry_msgs/msg/PoseWithCovarianceStamped",
                    f"{base}/pose_cov", r.stamp_ns)
            i = kin_at.get((k, r.stamp_ns))
            tr = track.trajectory
            if i is None or tr is None:
                continue
            var = tr.variances[i] if tr.variances is not None else np.full((6, 3), np.nan)
            smooth = pose_msg(tr.positions[i], tr.quaternions[i])
            yield ser(ty["geometry_msgs/msg/PoseStamped"](header=header, pose=smooth),
                      "geometry_msgs/msg/PoseStamped", f"{base}/pose_smoothed", r.stamp_ns)
            twist = ty["geometry_msgs/msg/Twist"](linear=v3(tr.velocities[i]),
                                                  angular=v3(tr.angular_velocities[i]))
            yield ser(ty["geometry_msgs/msg/TwistStamped"](header=header, twist=twist),
                      "geometry_msgs/msg/TwistStamped", f"{base}/twist", r.stamp_ns)
            twc = ty["geometry_msgs/msg/TwistWithCovariance"](
                twist=twist, covariance=rate_covariance(var, "twist"))
            yield ser(ty["geometry_msgs/msg/TwistWithCovarianceStamped"](header=header,
                                                                          twist=twc),
                      "geometry_msgs/msg/TwistWithCovarianceStamped", f"{base}/twist_cov",
                      r.stamp_ns)
            accel = ty["geometry_msgs/msg/Accel"](linear=v3(tr.accelerations[i]),
                                                  angular=v3(tr.angular_accelerations[i]))
            yield ser(ty["geometry_msgs/msg/AccelStamped"](header=header, accel=accel),
                      "geometry_msgs/msg/AccelStamped", f"{base}/accel", r.stamp_ns)
            awc = ty["geometry_msgs/msg/AccelWithCovariance"](
                accel=accel, covariance=rate_covariance(var, "accel"))
            yield ser(ty["geometry_msgs/msg/AccelWithCovarianceStamped"](header=header,
                                                                          accel=awc),
                      "geometry_msgs/msg/AccelWithCovarianceStamped", f"{base}/accel_cov",
                      r.stamp_ns)


def write_poses_mcap(out: Path | str, run: TrackRun, *, overwrite: bool = False) -> Path:
    """Write the run's messages: one bare MCAP file for ``*.mcap``, else a rosbag2 folder.

    Args:
        out: the ``.mcap`` file or the rosbag2 folder.
        run: the tracking run.
        overwrite: replace an existing ``out``.

    Returns:
        The file or folder written.

    Raises:
        InputError: ``out`` exists and not ``overwrite``, or cannot be written.
    """
    from calib_ros.io.bags import write_messages_bag

    out = Path(out)
    msgs = _messages(run)
    if out.suffix != ".mcap":
        return write_messages_bag(out, msgs, overwrite=overwrite)
    if out.exists() and not overwrite:
        raise InputError(f"{out} exists; allow overwriting it (overwrite) or choose another "
                         "output")
    if not out.parent.is_dir():
        raise InputError(f"the folder of {out} does not exist; create it or choose another "
                         "output")
    try:
        # In the destination folder: the final move is a same-file-system atomic rename.
        with tempfile.TemporaryDirectory(dir=out.parent) as tmp:
            folder = write_messages_bag(Path(tmp) / out.stem, msgs)
            os.replace(folder / f"{out.stem}.mcap", out)
    except OSError as err:
        raise InputError(f"cannot write {out}: {err.strerror}; choose another output") \
            from None
    return out


__all__ = ["CSV_COLUMNS", "write_poses_csv", "write_poses_mcap"]
