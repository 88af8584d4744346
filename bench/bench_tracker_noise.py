"""What the tracker's noise model rests on: detection errors against the truth, per marker type.

Renders the tracking scenes of ``bench_tracker.py`` (4 bodies, ArUco plates or dot wands,
640x480 and 1280x720) and compares every detection with the projection of its true model
point, per camera (METHODS.md section 7a). Per marker type (dot centroids, ArUco corners,
ArUco centres) it prints, in px per image axis:

- ``rms``: the total error;
- ``inset``: for corners, the mean error along the inward direction (the corner inset
  beta of eq. 20b) and the rms about it;
- ``epipolar``: the pixel noise the tracker's estimate would give (eq. 3c on the true pairs
  only: median(2 rms^2) / median(chi2(1)) over the epipolar errors of eq. 3b), and the same
  over every epipolar candidate pair of dots (ghost pairs of two different dots included),
  untrimmed and trimmed at k = 3 sigma as ``PixelNoise`` trims;
- ``common``: the part of the error shared by the two images of a point,
  cov(e_left, e_right) per axis (its square root), which the epipolar errors cannot see
  (they see e_left - e_right); ``persistent``: the rms over points of each point's mean
  error over the frames (a bias that stays with the point; for corners, the inset
  included); ``within body``: the mean correlation of the errors of two points of one
  body in one image (dots: a part common to the body's dots); for corners ``twist``: the
  rms over (frame, body, camera) of the mean tangential error of the body's corners (the
  inward direction turned +90 degrees: a common turn of every marker about its centre,
  the twist of METHODS.md eq. 20f), beside what independent errors would give, and per
  body; for dots ``outward mean``: the mean error
  along the direction away from the principal point (vignetting pulls inward), and
  ``phase bias``: the largest mean error over 8 bins of the true point's sub-pixel
  position (per axis; a bias of the sampling, shared in y by a point's two images on a
  rig with horizontal rows);
- for ArUco corners and centres, the rms by thirds of how each marker appears: its size
  (the square root of its image quad's area), its slant (the angle between its normal and
  the ray to its centre), its centre's distance from the principal point and its
  clearance (how near another marker's image or the border is, in cells); for centres
  the four (body, marker, camera) series with the largest rms, with the frames they are
  seen in, their mean error and mean slant (a marker seen in few frames is a marginal
  detection: at the edge of view or partly hidden);
- ``white``: with ``--seeds S``, the rms spread of the same frames rendered with S noise
  seeds (the part that the image noise makes; the rest is a bias of the geometry);
- on fisheye rigs, ``square fit``: the centres as the diagonals' intersection (on the
  sphere, ``markers.diagonal_centers``) against the fitted square's (``centers_for``,
  METHODS.md eq. 20g), in bins of how far apart the two are; with ``--alone N``, the
  ArUco centres of the first N frames, each marker also rendered alone (the other faces,
  its plate's neighbours included, left out), both centres: the part of the error that
  the neighbouring faces' occlusion makes.
- on fisheye rigs' ArUco scenes, ``per marker``: per body each marker's centre error (rms
  in x and y) in each image, beside the noise the tracker (given the same frames)
  estimates for it (METHODS.md eq. 20i), and its one-floor model sqrt(sigma^2 + b^2).

Run: ``OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_tracker_noise.py [--frames 24]
[--seeds 0] [--supersample 3]`` (about a minute per 24 frames of each scene, rendering;
``--supersample 8``: the renderer's own sampling error mostly gone, 7x the time). The
scenes use noise seed 1 (``bench_tracker.py`` renders seed 0), the ``--seeds`` renders
seeds 100 on. ``--baseline-scene 1101``: the pendulum + helix scene of
``bench_tracker_baseline.py`` with that seed instead (the corners' twist per body: the
pendulum turns about a nearly optical axis, METHODS.md eq. 20f).
"""

from __future__ import annotations

import argparse
import itertools

import cv2
import numpy as np
from bench_tracker import rig_720p

from calib_ros.core.camera import CameraModel
from calib_ros.core.rotation import perpendicular_axes
from calib_ros.core.targets import Target
from calib_ros.synth.render import RenderOptions, render_view
from calib_ros.synth.rig import StereoRig, default_rig, fisheye_rig
from calib_ros.synth.scenes import frame_rng
from calib_ros.synth.tracking import (
    FISHEYE_DISTANCE_M,
    FISHEYE_SPREAD,
    TrackingScene,
    tracking_scene,
)
from calib_ros.tracking.batch_pose import BatchReprojection
from calib_ros.tracking.bodies import marker_corners
from calib_ros.tracking.markers import (
    CHI2_1_MEDIAN,
    EpipolarMatcher,
    FiducialDetections,
    detect_dots,
    detect_fiducials,
    diagonal_centers,
    square_centers,
)
from calib_ros.tracking.tracker import Tracker, TrackerOptions

K_SIGMA = 3.0
#: a dot whose nearest other dot's image is closer than this many diameters (centre to
#: centre) is "crowded" (the plates are 1.7 diameters wide: their surrounds overlap)
NEAR_DIAMETERS = 2.5


def _errors(markers: str, rig: StereoRig, n: int, seed: int, supersample: int = 3,
            n_bodies: int = 4, disc_offset: bool = False, tracker: Tracker | None = None
            ) -> tuple[dict[tuple, list], list[np.ndarray], list[np.ndarray]]:
    """Per (frame, point, camera) the detection error and the inward unit vector (corners).

    Dots are detected as the tracker detects them by default (centroids), with
    ``disc_offset`` moved to the image of the disc's centre (``detect_dots(camera=)``, eq. 3f).
    A ``tracker`` (of the scene's bodies) is given every frame (its noise model's estimates).
    Returns the errors by key (frame, body, point, kind, camera) -> (error (2,), inward
    (2,) or None), the epipolar errors of the true pairs and of every dot candidate pair.
    """
    fisheye = rig.left.is_fisheye
    scene = tracking_scene(markers=markers, n_frames=n, n_bodies=n_bodies, rig=rig, seed=seed,
                           options=RenderOptions(noise_sigma=1.5, blur_sigma_px=0.6,
                                                 vignetting=0.12, supersample=supersample),
                           **_placement(rig))
    batch = BatchReprojection(rig.left, rig.right, rig.R, rig.T)
    matcher = EpipolarMatcher(rig.left, rig.right, rig.R, rig.T, tol_px=2.0,
                              max_disparity_px=7.5 * rig.left.fx * np.linalg.norm(rig.T))
    poses = ((np.eye(3), np.zeros(3)), (rig.R, rig.T))
    out: dict[tuple, list] = {}
    sse_true, sse_cand = [], []
    for i in range(n):
        images = _frame(scene, i, tracker)
        found: list[dict[tuple, np.ndarray]] = [{}, {}]
        dots = []
        for c, (img, cam) in enumerate(zip(images, (rig.left, rig.right), strict=True)):
            Rc, Tc = poses[c]
            if markers == "dots":
                det_dots = detect_dots(img, camera=cam if disc_offset else None)
                D, areas = det_dots.centers, det_dots.areas_px
                dots.append(D)
            else:
                det = detect_fiducials(img, "DICT_4X4_50", camera=cam)
                cen = det.centers_for(cam)
                move, raw_cen = _diagonal(cam, det, cen)
            if markers == "dots":  # every dot's true image, for the neighbour distances
                every = np.vstack([cam.project((b.points @ scene.state(i, k).R.T
                                                + scene.state(i, k).position) @ Rc.T + Tc)
                                   for k, b in enumerate(scene.bodies)])
            for k, b in enumerate(scene.bodies):
                s = scene.state(i, k)
                if markers == "dots":
                    Xc = (b.points @ s.R.T + s.position) @ Rc.T + Tc
                    uv = cam.project(Xc)
                    for j, u in enumerate(uv):
                        d = np.linalg.norm(D - u, axis=1)
                        if len(d) and d.min() < 1.0:
                            found[c][(k, j, "dot")] = D[d.argmin()]
                            gaps = np.linalg.norm(every - u, axis=1)
                            gap = np.sort(gaps)[1] / (2 * np.sqrt(areas[d.argmin()] / np.pi))
                            theta = np.degrees(np.arctan2(np.hypot(*Xc[j, :2]), Xc[j, 2]))
                            out[(i, k, j, "dot", c)] = (
                                D[d.argmin()] - u, u,
                                (gap, theta, _disc_offset(cam, Xc[j], b.dot_diameter_m)))
                    continue
                for m in b.markers:
                    w = np.flatnonzero(det.ids == m.marker_id)
                    if not len(w):
                        continue
                    centre = m.position - b.origin_offset_m
                    X = np.vstack([marker_corners(b.marker_size_m) @ m.R_body_marker.T
                                   + centre, centre])
                    Xc = (X @ s.R.T + s.position) @ Rc.T + Tc
                    uv = cam.project(Xc)
                    obs = np.vstack([det.corners[w[0]], cen[w[0]]])
                    geom = (*_marker_geometry(cam, Xc, uv, Rc @ s.R @ m.R_body_marker[:, 2]),
                            _clearance(det.corners, w[0], img.shape))
                    geom = (*geom, float(move[w[0]]), *(raw_cen[w[0]] - uv[4]))
                    for j in range(5):
                        kind = "centre" if j == 4 else "corner"
                        inward = uv[4] - uv[j]
                        inward = inward / np.linalg.norm(inward) if j < 4 else None
                        out[(i, k, (m.marker_id, j), kind, c)] = (obs[j] - uv[j], inward, geom)
                        found[c][(k, (m.marker_id, j), kind)] = obs[j]
        if fisheye:  # (eq. 3b's first-order error is written for pinhole lenses)
            continue
        both = [key for key in found[0] if key in found[1] and key[2] != "corner"]
        if both:
            sse_true.append(batch.epipolar_sse(np.array([found[0][q] for q in both]),
                                               np.array([found[1][q] for q in both])))
        if markers == "dots":
            cand = matcher.candidates(dots[0], dots[1])
            sse_cand.append(batch.epipolar_sse(dots[0][cand.left], dots[1][cand.right]))
    return out, sse_true, sse_cand


def _frame(scene: TrackingScene, i: int, tracker: Tracker | None
           ) -> tuple[np.ndarray, np.ndarray]:
    """Frame ``i``'s images, given to ``tracker`` first when there is one."""
    images = scene.render_frame(i)
    if tracker is not None:
        tracker.process(int(scene.left_stamps_ns[i]), *images)
    return images


def _noise_model_tracker(markers: str, rig: StereoRig, n: int, seed: int, n_bodies: int
                         ) -> Tracker | None:
    """On fisheye rigs' ArUco scenes, a tracker of the scene's bodies (whose per-point noise
    model, METHODS.md eq. 20i, :func:`_per_marker_lines` prints); else None."""
    if not (rig.left.is_fisheye and markers == "aruco"):
        return None
    scene = tracking_scene(markers=markers, n_frames=n, n_bodies=n_bodies, rig=rig,
                           seed=seed, **_placement(rig))
    return Tracker(rig.left, rig.right, rig.R, rig.T, scene.bodies,
                   options=TrackerOptions(mode="causal"))


def _marker_geometry(cam, Xc: np.ndarray, uv: np.ndarray, normal: np.ndarray
                     ) -> tuple[float, float, float]:
    """How a marker appears: (size px, slant deg, radius px) (``by`` lines of the report).

    Size: the square root of its true image quad's area; slant: the angle between its
    normal and the ray to its centre; radius: its centre's distance from the principal
    point.
    """
    d1, d2 = uv[2] - uv[0], uv[3] - uv[1]
    size = float(np.sqrt(0.5 * abs(d1[0] * d2[1] - d1[1] * d2[0])))
    ray = Xc[4] / np.linalg.norm(Xc[4])
    slant = float(np.degrees(np.arccos(min(abs(ray @ normal), 1.0))))
    return size, slant, float(np.hypot(uv[4, 0] - cam.cx, uv[4, 1] - cam.cy))


def _clearance(corners: np.ndarray, i: int, shape: tuple[int, ...]) -> float:
    """How far detected marker ``i``'s quad is from the others' and the image border, in
    cells of the marker (its mean side / 6: a 4x4 marker with its black border): the
    nearest of its corners to another quad or the border, and of another's corners to it."""
    q = corners[i].astype(np.float32)
    cell = float(np.mean(np.linalg.norm(np.roll(q, -1, axis=0) - q, axis=1))) / 6.0
    h, w = shape[:2]
    d = float(min(q[:, 0].min(), q[:, 1].min(), w - 1 - q[:, 0].max(), h - 1 - q[:, 1].max()))
    for j, other in enumerate(corners):
        if j == i:
            continue
        o = other.astype(np.float32)
        for a, b in ((q, o), (o, q)):
            for p in a:
                d = min(d, -cv2.pointPolygonTest(b.reshape(-1, 1, 2), (float(p[0]), float(p[1])),
                                                 True))
    return d / cell


def _by_geometry(e: np.ndarray, geom: np.ndarray) -> str:
    """RMS of (N, 2) errors in thirds of each of the (N, 4) geometry columns."""
    parts = []
    for j, name in enumerate(("size", "slant", "radius", "clearance")):
        digits = 1 if name == "clearance" else 0
        edges = np.quantile(geom[:, j], [0, 1 / 3, 2 / 3, 1])
        bins = np.clip(np.searchsorted(edges, geom[:, j], side="right") - 1, 0, 2)
        parts.append(f"{name} " + ", ".join(
            f"{edges[b]:.{digits}f}-{edges[b + 1]:.{digits}f}: {_rms(e[bins == b]):.3f}"
            for b in range(3)))
    return "; ".join(parts)


def _geometry_lines(kind: str, keys: list[tuple], e: np.ndarray, geom: np.ndarray,
                    n: int, fisheye: bool,
                    model: tuple[dict[tuple, list], Tracker | None] = ({}, None)) -> str:
    """The rms by marker geometry; for centres the 4 (body, marker, camera) series of the
    largest rms error too, on a fisheye the square fit's line (:func:`_square_fit_line`),
    and with a tracker in ``model`` (the errors, the tracker) :func:`_per_marker_lines`."""
    line = (f"      {kind} rms by thirds of marker size (px), slant (deg), radius from the "
            f"principal point (px), clearance (cells): " + _by_geometry(e, geom[:, :4]))
    if kind != "centre":
        return line
    if fisheye:
        line += "\n" + _square_fit_line(e, geom)
    if model[1] is not None:
        line += "\n" + _per_marker_lines(*model)
    series: dict[tuple, list[int]] = {}
    for i, q in enumerate(keys):
        series.setdefault((q[1], q[2][0], q[4]), []).append(i)
    worst = sorted(series.items(), key=lambda kv: -_rms(e[kv[1]]))[:4]
    return line + "\n" + (
        f"      worst centres (body, marker, camera: frames seen of {n}, rms, mean error, "
            "mean slant): " + "; ".join(
                f"{b} {m} {c}: {len(ix)}, {_rms(e[ix]):.3f} px, "
                f"({e[ix, 0].mean():+.3f}, {e[ix, 1].mean():+.3f}) px, "
                f"{geom[ix, 1].mean():.0f} deg, clearance {geom[ix, 3].min():.1f} cells"
                for (b, m, c), ix in worst))


def _per_marker_lines(out: dict[tuple, list], tracker: Tracker) -> str:
    """Per body, each marker's centre error per image and axis against the noise model.

    The rms of the error in x and y of each (marker, camera) series (px), beside the
    tracker's estimate of that series' noise after the last frame (METHODS.md eq. 20i;
    sigma^2 + b^2 before its estimate: the pixel noise and the detector's floor alone).
    """
    floor = float(np.hypot(tracker.sigma_px, tracker.options.bias_floor_px))
    lines = [f"      per marker (fisheye centres, eq. 20i): rms x, y (px) / the tracker's "
             f"noise model (sigma {tracker.sigma_px:.3f}, with the floor {floor:.3f} px)"]
    for k, body in enumerate(tracker.bodies):
        sd = tracker.point_pixel_sd(k)
        parts = []
        for m in body.marker_ids:
            row = list(body.point_ids).index(m)
            for c in (0, 1):
                e = np.array([v[0] for q, v in out.items()
                              if q[1] == k and q[2] == (m, 4) and q[4] == c])
                if not len(e):
                    continue
                r = np.sqrt(np.mean(e**2, axis=0))
                model = "-" if sd is None or not np.isfinite(sd[row, c]).all() else \
                    f"{sd[row, c, 0]:.3f} {sd[row, c, 1]:.3f}"
                parts.append(f"{m}{'LR'[c]} ({len(e)}) {r[0]:.3f} {r[1]:.3f} / {model}")
        lines.append(f"        body {k}: " + "; ".join(parts))
    return "\n".join(lines)


def _diagonal(cam: CameraModel, det: FiducialDetections, cen: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    """Per marker of ``det`` the centre as the diagonals' intersection (on the sphere) and
    its distance (px) from ``cen``, the fitted square's (METHODS.md eq. 20g; fisheye only:
    on pinhole cameras ``cen`` and 0)."""
    if not cam.is_fisheye or not len(det):
        return np.zeros(len(det)), cen
    diag = diagonal_centers(det.corners, cam)
    return np.linalg.norm(diag - cen, axis=1), diag


def _square_fit_line(e: np.ndarray, geom: np.ndarray) -> str:
    """Fisheye centres: the diagonals' intersection against the fitted square's (METHODS.md
    eq. 20g), by how far apart the two are.

    ``geom`` columns 4-6: that distance (px) and the diagonals' centre's error (2,).
    """
    move, before = geom[:, 4], geom[:, 5:7]
    edges = (0.0, 0.05, 0.1, 0.2, np.inf)
    return ("      square fit (eq. 20g): centre rms as the diagonals' intersection "
            f"{_rms(before):.4f} px, the fitted square's {_rms(e):.4f} px; by their distance "
            "(px): " + ", ".join(
                f"{lo:g}-{hi:g}: {m.sum()} centres, {_rms(before[m]):.3f} -> {_rms(e[m]):.3f}"
                for lo, hi in itertools.pairwise(edges)
                if (m := (move >= lo) & (move < hi)).any()))


def alone_report(rig: StereoRig, n: int, seed: int = 1) -> None:
    """``--alone N``: ArUco centres of the first ``n`` frames, each marker in its scene and
    rendered alone (the other faces, its plate's neighbours included, left out), centres as
    the diagonals' intersection and as the fitted square's (eq. 20g): what the neighbouring
    faces' occlusion costs."""
    scene = tracking_scene(markers="aruco", n_frames=n, n_bodies=4, rig=rig, seed=seed,
                           options=RenderOptions(noise_sigma=1.5, blur_sigma_px=0.6,
                                                 vignetting=0.12), **_placement(rig))
    poses = ((np.eye(3), np.zeros(3)), (rig.R, rig.T))
    err: dict[tuple[str, bool], list[np.ndarray]] = {}
    for i in range(n):
        for c, img in enumerate(scene.render_frame(i)):
            cam, (Rc, Tc) = (rig.left, rig.right)[c], poses[c]
            target = scene.target(i, c)
            full = detect_fiducials(img, "DICT_4X4_50", camera=cam)
            for k, b in enumerate(scene.bodies):
                s = scene.state(i, k)
                uv = cam.project((b.points @ s.R.T + s.position) @ Rc.T + Tc)
                for j, m in enumerate(b.marker_ids):
                    if m not in full.ids:
                        continue
                    face = tuple(f for f in target.faces if f.name == f"{b.name}/{m}")
                    one = render_view(cam, Target("alone", face), Rc, Tc,
                                      options=scene.options, rng=frame_rng(seed, i, c))
                    single = detect_fiducials(one, "DICT_4X4_50", camera=cam)
                    if m not in single.ids:
                        continue
                    for label, det in (("scene", full), ("alone", single)):
                        q = det.corners[det.ids == m]
                        for fit, centre in ((False, diagonal_centers(q, cam)),
                                            (True, square_centers(q, cam))):
                            err.setdefault((label, fit), []).append(centre[0] - uv[j])
    r = {key: _rms(np.array(v)) for key, v in err.items()}
    print(f"      markers alone ({n} frames, {len(err[('alone', True)])} centres): rms in the "
          f"scene / rendered alone: diagonals' intersection {r[('scene', False)]:.4f} / "
          f"{r[('alone', False)]:.4f} px, fitted square {r[('scene', True)]:.4f} / "
          f"{r[('alone', True)]:.4f} px")


def _disc_offset(cam: CameraModel, X: np.ndarray, diameter_m: float) -> np.ndarray:
    """(2,) the centroid of a disc's image minus the image of its centre (px).

    The disc at ``X`` (camera frame, m) faces the camera (as the scenes render dots); its
    image's centroid is the mean of the projections of a 41 x 41 grid on the disc, each
    weighted by the image area of its cell (the determinant of the projection's Jacobian,
    by central differences): the geometric offset of a centroid from the centre's image
    (perspective and lens, the second-order term of the projection across the dot).
    """
    n = X / np.linalg.norm(X)
    e1, e2 = perpendicular_axes(n)
    r = 0.5 * diameter_m
    g = np.linspace(-r, r, 41)
    a, b = (v.ravel() for v in np.meshgrid(g, g))
    inside = a * a + b * b <= r * r
    a, b = a[inside], b[inside]
    h = 1e-3 * r

    def proj(da: float, db: float) -> np.ndarray:
        return cam.project(X + np.outer(a + da, e1) + np.outer(b + db, e2))

    Ja = (proj(h, 0) - proj(-h, 0)) / (2 * h)
    Jb = (proj(0, h) - proj(0, -h)) / (2 * h)
    w = np.abs(Ja[:, 0] * Jb[:, 1] - Ja[:, 1] * Jb[:, 0])
    return (w[:, None] * proj(0, 0)).sum(0) / w.sum() - cam.project(X[None])[0]


def _placement(rig: StereoRig) -> dict[str, float]:
    """The scene's placement for ``rig``: ``bench_tracker.py``'s for fisheye rigs."""
    if rig.left.is_fisheye:
        return {"distance_m": FISHEYE_DISTANCE_M, "spread": FISHEYE_SPREAD}
    return {}


def _sigma(sse: np.ndarray, trim: bool = False) -> float:
    s2 = np.median(sse) / CHI2_1_MEDIAN
    if trim:
        s2 = np.median(sse[sse <= K_SIGMA**2 * s2]) / CHI2_1_MEDIAN
    return float(np.sqrt(s2))


def report(markers: str, rig: StereoRig, n: int, n_seeds: int, supersample: int = 3,
           seed: int = 1, n_bodies: int = 4, disc_offset: bool = False) -> None:
    tracker = _noise_model_tracker(markers, rig, n, seed, n_bodies)
    out, sse_true, sse_cand = _errors(markers, rig, n, seed, supersample, n_bodies,
                                      disc_offset, tracker)
    w, h = rig.left.image_size
    kinds = ("dot",) if markers == "dots" else ("corner", "centre")
    for kind in kinds:
        keys = [q for q in out if q[3] == kind]
        e = np.array([out[q][0] for q in keys])
        line = f"{markers:5s} {w}x{h} {kind:6s}: {len(e)} detections, rms {_rms(e):.4f} px"
        if kind == "corner":
            d = np.array([out[q][1] for q in keys])
            along = np.einsum("ij,ij->i", e, d)
            line += (f"; inset {along.mean():.4f} px, rms about it "
                     f"{_rms(e - along.mean() * d):.4f} px")
        pairs = [(out[q][0], out[(*q[:4], 1)][0]) for q in keys
                 if q[4] == 0 and (*q[:4], 1) in out]
        if kind == "corner":  # the inset is modelled: its mean out of the common part
            pairs = [(a - b_in, c - b_in) for (a, c), b_in in zip(pairs, [
                along.mean() * out[q][1] for q in keys if q[4] == 0 and (*q[:4], 1) in out],
                strict=True)]
        L = np.array([p[0] for p in pairs])
        R = np.array([p[1] for p in pairs])
        cov = np.mean((L - L.mean(0)) * (R - R.mean(0)), axis=0)
        common = np.sqrt(np.maximum(cov, 0.0))
        per_point: dict[tuple, list] = {}
        for q in keys:
            per_point.setdefault(q[1:], []).append(out[q][0])
        persistent = np.array([np.mean(v, axis=0) for v in per_point.values() if len(v) > 1])
        groups: dict[tuple, list] = {}
        for q in keys:
            groups.setdefault((q[0], q[1], q[4]), []).append(out[q][0])
        prods = [a * b for g in groups.values() for i, a in enumerate(g) for b in g[i + 1:]]
        within = np.mean(prods, axis=0) / np.mean(np.square(e), axis=0)
        if kind == "corner":
            turns: dict[tuple, list] = {}
            for q in keys:
                d = out[q][1]
                turns.setdefault((q[0], q[1], q[4]), []).append(
                    out[q][0] @ np.array([-d[1], d[0]]))
            tw = np.array([np.mean(v) for v in turns.values()])
            iid = np.sqrt(np.mean(np.concatenate([np.square(v) for v in turns.values()]))
                          / np.mean([len(v) for v in turns.values()]))
            per_body = [np.sqrt(np.mean([np.mean(v) ** 2 for q, v in turns.items()
                                         if q[1] == k])) for k in range(n_bodies)]
            line += (f"; twist {np.sqrt(np.mean(tw**2)):.4f} px (independent: {iid:.4f}; "
                     f"per body {', '.join(f'{v:.4f}' for v in per_body)})")
        if kind == "dot":  # the vignetting's pull and the sub-pixel phase's (module doc)
            cams = (rig.left, rig.right)
            u = np.array([out[q][1] for q in keys])
            out_dir = u - np.array([[cams[q[4]].cx, cams[q[4]].cy] for q in keys])
            out_dir /= np.linalg.norm(out_dir, axis=1, keepdims=True)
            phase = u - np.rint(u)
            bins = np.clip(((phase + 0.5) * 8).astype(int), 0, 7)
            lock = max(abs(e[bins[:, a] == b_, a].mean()) for a in (0, 1) for b_ in range(8)
                       if (bins[:, a] == b_).any())
            line += (f"; outward mean {np.einsum('ij,ij->i', e, out_dir).mean():+.4f} px, "
                     f"phase bias {lock:.4f} px")
            extra = np.array([out[q][2][:2] for q in keys])
            geo = np.array([out[q][2][2] for q in keys])
            gap, theta = extra[:, 0], extra[:, 1]
            near = gap < NEAR_DIAMETERS
            line += (f"\n      geometry: centroid of a disc's image vs its centre's image rms "
                     f"{_rms(geo):.4f} px (max {np.abs(geo).max():.4f}; "
                     + ("removed by eq. 3f" if disc_offset else "in the errors") + ") by off-axis "
                     "angle: " + ", ".join(
                         f"{lo}-{hi} deg {_rms(e[m]):.4f} px (geometry {_rms(geo[m]):.4f},"
                         f" n {m.sum()})" for lo, hi in ((0, 30), (30, 60), (60, 100))
                         if (m := (theta >= lo) & (theta < hi)).any())
                     + f"\n      neighbours: {near.sum()} of {len(e)} detections have another "
                     f"dot's image within {NEAR_DIAMETERS:g} diameters: rms "
                     + (f"{_rms(e[near]):.4f} px (max {np.abs(e[near]).max():.3f})"
                        if near.any() else "-")
                     + f", the others {_rms(e[~near]):.4f} px (max {np.abs(e[~near]).max():.3f})")
        line += (f"; common (x, y) {common[0]:.4f} {common[1]:.4f} px "
                 f"(correlation {np.mean(cov / np.sqrt(np.var(L, 0) * np.var(R, 0))):.2f}); "
                 f"persistent {_rms(persistent):.4f} px; within body {np.mean(within):.2f}")
        print(line)
        if kind != "dot":
            print(_geometry_lines(kind, keys, e, np.array([out[q][2] for q in keys]), n,
                                  rig.left.is_fisheye, (out, tracker)))
    if sse_true:
        st = np.concatenate(sse_true)
        msg = f"      epipolar noise estimate: true pairs {_sigma(st):.4f} px"
        if sse_cand:
            sc = np.concatenate(sse_cand)
            msg += (f"; every candidate pair ({len(sc)} for {len(st)} true) {_sigma(sc):.4f} "
                    f"px, trimmed at {K_SIGMA:g} sigma {_sigma(sc, True):.4f} px")
        print(msg)
    if n_seeds:
        spread = []
        frames = min(n, 4)
        runs = [_errors(markers, rig, frames, 100 + s, supersample, n_bodies, disc_offset)[0]
                for s in range(n_seeds)]
        for q in runs[0]:
            v = [r[q][0] for r in runs if q in r]
            if len(v) == n_seeds:
                spread.append(np.array(v) - np.mean(v, axis=0))
        s = np.concatenate(spread)
        print(f"      white (image noise) part: {_rms(s) * np.sqrt(n_seeds / (n_seeds - 1)):.4f}"
              f" px ({n_seeds} seeds x {frames} frames)")


def _rms(e: np.ndarray) -> float:
    """RMS per image axis of (N, 2) errors."""
    return float(np.sqrt(np.mean(np.square(e))))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument("--seeds", type=int, default=0,
                        help="also render the first 4 frames with this many noise seeds")
    parser.add_argument("--markers", nargs="+", default=["dots", "aruco"])
    parser.add_argument("--supersample", type=int, default=3,
                        help="render samples per pixel side (the scenes' default 3)")
    parser.add_argument("--dot-disc-offset", action="store_true",
                        help="dot centroids moved to the image of the disc's centre (eq. 3f)")
    parser.add_argument("--fisheye", type=float, nargs="*", default=[], metavar="FOV",
                        help="instead of the pinhole rigs, 640x480 equidistant rigs of these "
                             "fields of view (deg), placed as bench_tracker.py --fisheye")
    parser.add_argument("--alone", type=int, default=0, metavar="FRAMES",
                        help="fisheye ArUco: also each marker of the first FRAMES frames "
                             "rendered alone (its neighbours' occlusion; eq. 20g)")
    parser.add_argument("--baseline-scene", type=int, default=None, metavar="SEED",
                        help="instead, the 2-body pendulum + helix scene of "
                             "bench_tracker_baseline.py with this seed, default rig")
    args = parser.parse_args()
    rigs = [(f"fisheye {f:g} deg: ", fisheye_rig(f)) for f in args.fisheye] or \
        [("", default_rig()), ("", rig_720p())]
    for markers in args.markers:
        for label, rig in rigs:
            print(label, end="")
            if args.baseline_scene is not None:
                report(markers, default_rig(), args.frames, args.seeds, args.supersample,
                       args.baseline_scene, 2, args.dot_disc_offset)
                break
            report(markers, rig, args.frames, args.seeds, args.supersample,
                   disc_offset=args.dot_disc_offset)
            if args.alone and markers == "aruco" and rig.left.is_fisheye:
                alone_report(rig, args.alone)


if __name__ == "__main__":
    main()
