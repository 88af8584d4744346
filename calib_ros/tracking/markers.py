"""Marker detection and stereo correspondence for the tracker (METHODS.md section 7).

Two kinds of markers:

- Fiducials (ArUco and AprilTag dictionaries of ``cv2.aruco``): :func:`detect_fiducials`
  runs ``cv2.aruco.ArucoDetector`` with sub-pixel corner refinement; the id of a marker
  gives its left/right correspondence and its body.
- Dots (bright or dark discs/spheres): :func:`detect_dots` finds blobs by a threshold and
  connected components and returns windowed centroids of the dots with their local
  background plane and gain slope removed (sub-pixel; hand-written: OpenCV's
  SimpleBlobDetector returns contour centroids of a binary image, which are quantized).
  Dots have no identity: :class:`EpipolarMatcher` pairs left and right dots
  whose rectified rows agree within a tolerance with positive disparity (every candidate,
  ambiguities included), and :func:`label_dots` assigns triangulated candidates to bodies
  by their known inter-marker distances (an interpretation-tree search with pruning; each
  left and each right dot is used at most once).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
from numba import njit
from numpy.typing import NDArray

from calib_ros.core.camera import CameraModel
from calib_ros.core.errors import ImageFormatError, InputError
from calib_ros.core.pinhole_kernels import _lens_pixel_kernel, lens_arrays
from calib_ros.core.pose import extrinsics_from_homographies
from calib_ros.core.rotation import perpendicular_axes, rotvec_to_matrix, skew_rows
from calib_ros.core.stereo import rectify, rectify_points
from calib_ros.core.targets import aruco_dictionary

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Median of the chi-square distribution with 1 degree of freedom.
CHI2_1_MEDIAN = 0.454936


def _gray(image: NDArray[np.generic]) -> NDArray[np.uint8]:
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] in (3, 4):
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    if img.ndim != 2:
        raise ImageFormatError(f"expected a grey (H, W) or colour (H, W, 3) image, got shape "
                               f"{img.shape}")
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    if img.dtype != np.uint8:
        raise ImageFormatError(f"expected uint8 or uint16 pixels, got {img.dtype}")
    return np.ascontiguousarray(img)


# ----------------------------------------------------------------------------- fiducials


@njit("UniTuple(float64, 2)(float64[:, :, ::1], int64)", cache=True, nogil=True,
      error_model="numpy")
def _crossing_kernel(q: FloatArray, i: int) -> tuple[float, float]:
    """The intersection of the diagonals of marker ``i``'s corners ``q[i]`` (4, 2) (px).

    The lines through opposite corners and their crossing in homogeneous coordinates
    ((x0, y0, 1) x (x2, y2, 1) and (x1, y1, 1) x (x3, y3, 1), cross products written out).
    """
    x0, y0, x1, y1 = q[i, 0, 0], q[i, 0, 1], q[i, 1, 0], q[i, 1, 1]
    x2, y2, x3, y3 = q[i, 2, 0], q[i, 2, 1], q[i, 3, 0], q[i, 3, 1]
    a1, b1, c1 = y0 - y2, x2 - x0, x0 * y2 - y0 * x2
    a2, b2, c2 = y1 - y3, x3 - x1, x1 * y3 - y1 * x3
    w = a1 * b2 - b1 * a2
    return (b1 * c2 - c1 * b2) / w, (c1 * a2 - a1 * c2) / w


@njit("float64[:, ::1](float64[:, :, ::1])", cache=True, nogil=True, error_model="numpy")
def _centers_kernel(q: FloatArray) -> FloatArray:
    """(M, 2) marker centres of (M, 4, 2) corners (:func:`_crossing_kernel` of each).

    Hand-written loops: numpy's per-call cost on a frame's few markers exceeds the
    arithmetic.
    """
    out = np.empty((q.shape[0], 2))
    for i in range(q.shape[0]):
        out[i, 0], out[i, 1] = _crossing_kernel(q, i)
    return out


@dataclass(frozen=True, slots=True, eq=False)
class FiducialDetections:
    """Fiducials found in one image.

    Attributes:
        ids: (M,) marker ids (ascending; ids seen twice in one image are dropped).
        corners: (M, 4, 2) corner pixels (OpenCV order: top-left, top-right, bottom-right,
            bottom-left of the printed marker), sub-pixel refined.
        duplicates: ids seen more than once in the image (ambiguous, dropped).
    """

    ids: IntArray
    corners: FloatArray
    duplicates: tuple[int, ...] = ()

    @property
    def centers(self) -> FloatArray:
        """(M, 2) marker centres: the intersection of the diagonals (px).

        The projective image of the centre (exact for a planar square without lens
        distortion, whose effect over one marker is negligible); the inward bias of
        refined L-shaped corners cancels along each diagonal.

        Raises:
            ValueError: corners not (M, 4, 2).
        """
        if not len(self.ids):
            return np.zeros((0, 2))
        q = np.ascontiguousarray(self.corners, np.float64)
        if q.shape[1:] != (4, 2):  # (the kernel reads four corners of each unchecked)
            raise ValueError(f"marker corners must be (M, 4, 2), got {q.shape}")
        return _centers_kernel(q)

    def centers_for(self, camera: CameraModel) -> FloatArray:
        """(M, 2) marker centres for ``camera``'s lens model (px).

        A fisheye (``equidistant``): the centre of the square fitted to the four corners
        by least squares (:func:`square_centers`, METHODS.md eq. 20g). Other models:
        :attr:`centers`.

        Args:
            camera: the camera that took the image.

        Returns:
            (M, 2) centres (px).
        """
        if not camera.is_fisheye or not len(self.ids):
            return self.centers
        return square_centers(self.corners, camera)

    def __len__(self) -> int:
        return len(self.ids)


@lru_cache(maxsize=16)
def _aruco_detector(dictionary: str, refine_win_px: int) -> cv2.aruco.ArucoDetector:
    params = cv2.aruco.DetectorParameters()
    if refine_win_px == 0:  # the contour's corners (refined by the caller)
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE
        return cv2.aruco.ArucoDetector(aruco_dictionary(dictionary), params)
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    params.cornerRefinementWinSize = int(refine_win_px)
    # OpenCV >= 4.8 caps the window at relativeCornerRefinmentWinSize x the marker's cell
    # size (default 0.3: a 1-px window on small markers, 0.5 px RMS corner error measured on
    # rendered 28-px markers); 1.0 lets refine_win_px rule (0.2 px RMS, centres 0.05 px).
    params.relativeCornerRefinmentWinSize = 1.0
    params.cornerRefinementMaxIterations = 50
    params.cornerRefinementMinAccuracy = 0.005
    return cv2.aruco.ArucoDetector(aruco_dictionary(dictionary), params)


def detect_fiducials(image: NDArray[np.generic], dictionary: str, *,
                     refine_win_px: int = 3,
                     camera: CameraModel | None = None) -> FiducialDetections:
    """Detect ArUco/AprilTag markers of one dictionary with sub-pixel corners.

    With a fisheye ``camera`` OpenCV's corners of the marker's contour are refined in each
    marker's frame (:func:`refine_in_marker_frame`, METHODS.md section 7a) instead of by
    OpenCV's square windows in the image.

    Args:
        image: (H, W) grey or (H, W, 3) BGR image, uint8 (uint16 is shifted to 8 bits).
        dictionary: cv2.aruco dictionary name (``DICT_4X4_50``, ``DICT_APRILTAG_36h11``...).
        refine_win_px: half size of the corner refinement window (px); keep it below the
            marker's cell size in pixels (not used with a fisheye ``camera``: the window
            is then a fraction of each marker's cell).
        camera: the camera that took the image; only a fisheye (``equidistant``) one
            changes the result (None: the corners as OpenCV refines them).

    Returns:
        FiducialDetections (empty when none).

    Raises:
        InputError: unknown dictionary.
        ImageFormatError: unusable image.
    """
    gray = _gray(image)
    fisheye = camera is not None and camera.is_fisheye
    try:
        corners, ids, _ = _aruco_detector(dictionary, 0 if fisheye else int(refine_win_px)
                                          ).detectMarkers(gray)
    except cv2.error as err:
        raise InputError(f"ArUco detection failed on a {gray.shape} image: {err}") from err
    if ids is None or len(ids) == 0:
        return FiducialDetections(np.zeros(0, np.int64), np.zeros((0, 4, 2)))
    ids_a = np.asarray(ids, np.int64).reshape(-1)
    c = np.stack([np.asarray(k, float).reshape(4, 2) for k in corners])
    uniq, counts = np.unique(ids_a, return_counts=True)
    dup = tuple(int(i) for i in uniq[counts > 1])
    keep = ~np.isin(ids_a, dup)
    order = np.argsort(ids_a[keep], kind="stable")
    c = c[keep][order]
    if fisheye and len(c):
        assert camera is not None
        cells = int(aruco_dictionary(dictionary).markerSize) + 2  # (a 1-cell black border)
        c = refine_in_marker_frame(gray, c, cells, camera)
    return FiducialDetections(ids_a[keep][order], c, dup)


#: Criteria of the corner refinement (cornerRefinementMaxIterations, ...MinAccuracy).
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 0.005)
#: Half window of the corner refinement in a marker's frame (cells): a little under one
#: cell, so that the window stays clear of a neighbouring marker where the nearer one of
#: a plate's markers hides part of the other's margin (oblique views of the rendered
#: plates, 190-degree rig: with a whole cell some corners slide onto the neighbour).
_WINDOW_CELLS = 0.85
#: A marker's corners on the unit square, OpenCV's order.
_SQUARE = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])


def _virtual_views(rays: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Each marker's virtual pinhole camera, looking along its mean corner ray.

    Args:
        rays: (M, 4, 3) the corners' rays.

    Returns:
        B (M, 3, 3), rows the virtual camera's axes (z the mean ray), and p (M, 4, 2) the
        corners' normalized coordinates in it (unit focal).
    """
    z = rays.sum(axis=1)
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    x, y = perpendicular_axes(z)
    B = np.stack([x, y, z], axis=1)
    v = rays @ B.transpose(0, 2, 1)
    return B, v[..., :2] / v[..., 2:3]


def _frontal_map(corners: FloatArray, camera: CameraModel, side: FloatArray
                 ) -> Callable[[FloatArray], FloatArray]:
    """The map from each marker's frontal view (px) to the image (px), through the lens.

    The frontal view of marker m: the virtual pinhole camera looking along its centre
    ray (unit focal), then the homography of its corners onto the square of side
    ``side[m]`` px.

    Args:
        corners: (M, 4, 2) corners (px).
        camera: the camera.
        side: (M,) the frontal squares' sides (px).

    Returns:
        A function (M, N, 2) frontal points -> (M, N, 2) pixels.
    """
    M = len(corners)
    rays = camera.unproject(corners.reshape(-1, 2)).reshape(M, 4, 3)
    B, p = _virtual_views(rays)
    p = p.astype(np.float32)
    sq = (_SQUARE[None] * side[:, None, None]).astype(np.float32)
    H = np.stack([cv2.getPerspectiveTransform(sq[m], p[m]) for m in range(M)])
    # (a homography's scale is free, its sign too: made positive at the marker's centre,
    # so that the rays point forwards)
    H *= np.sign(H[:, 2, 0] * side / 2 + H[:, 2, 1] * side / 2 + H[:, 2, 2])[:, None, None]
    Gt = (B.transpose(0, 2, 1) @ H).transpose(0, 2, 1)

    def to_image(front: FloatArray) -> FloatArray:
        h = np.concatenate([front, np.ones((*front.shape[:-1], 1))], axis=-1)
        return camera.project((h @ Gt).reshape(-1, 3)).reshape(front.shape)

    return to_image


def _local_quadratic(to_image: Callable[[FloatArray], FloatArray], side: FloatArray,
                     step: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Second-order expansions of a frontal-to-image map at each corner of each marker.

    Central differences on a 3 x 3 stencil of spacing ``step`` (frontal px) about the
    corners of the squares of side ``side`` (M,): image = c + J d + Q . (dx^2, dx dy, dy^2)
    for a frontal offset d.

    Returns:
        ``(c, J, Q)``: (M, 4, 2) pixels of the corners, (M, 4, 2, 2) Jacobians and
        (M, 4, 3, 2) second-order coefficients.
    """
    M = len(side)
    g = np.array([-step, 0.0, step])
    st = np.stack(np.meshgrid(g, g), axis=-1).reshape(9, 2)  # (x, y), y slowest
    front = _SQUARE[None, :, None] * side[:, None, None, None] + st  # (M, 4, 9, 2)
    f = to_image(front.reshape(M, 36, 2)).reshape(M, 4, 3, 3, 2)  # [.., y, x, :]
    c = f[:, :, 1, 1]
    jx = (f[:, :, 1, 2] - f[:, :, 1, 0]) / (2 * step)
    jy = (f[:, :, 2, 1] - f[:, :, 0, 1]) / (2 * step)
    qxx = (f[:, :, 1, 2] - 2 * c + f[:, :, 1, 0]) / (2 * step**2)
    qyy = (f[:, :, 2, 1] - 2 * c + f[:, :, 0, 1]) / (2 * step**2)
    qxy = (f[:, :, 2, 2] - f[:, :, 0, 2] - f[:, :, 2, 0] + f[:, :, 0, 0]) / (4 * step**2)
    return c, np.stack([jx, jy], axis=-1), np.stack([qxx, qxy, qyy], axis=2)


def refine_in_marker_frame(gray: NDArray[np.uint8], corners: FloatArray, cells: int,
                           camera: CameraModel) -> FloatArray:
    """Corners of fiducials refined with windows shaped to each marker (METHODS.md 7a).

    ``cv2.cornerSubPix`` refines a corner over a square window of the image. Where a
    marker is seen obliquely and squeezed by a fisheye lens (off axis), that window
    reaches across the marker's white margin to the plate's edge or a neighbouring
    marker and pulls the corner away (``bench/bench_tracker_noise.py --fisheye 150 190``;
    not the edges' curvature: the same square window on a locally undistorted view does
    no better). Here the window is a square of the marker's own frame: each corner's
    neighbourhood is resampled (``cv2.remap``, bicubic) from a frontal view of the
    marker (the virtual pinhole camera looking along its centre ray, then the homography
    of its four corners onto a square with as many pixels per cell as the marker's
    longest side has, so the image is never shrunk), and ``cornerSubPix`` runs there
    with a half window of ``_WINDOW_CELLS`` cells (OpenCV's own rule,
    ``relativeCornerRefinmentWinSize``, applied where cells are square), which stays
    inside the margin. Its condition (every gradient orthogonal to the way to the
    corner) is unchanged by an affine map of the image, so this is ``cornerSubPix`` on
    the image with the window shaped to the marker. The frontal-to-image map about each
    corner is its second-order expansion (central differences on a stencil of half the
    tile, which did as well as mapping every pixel through the lens, for less), the same
    both ways. The corners are on tiles of one mosaic: one remap, and one
    ``cornerSubPix`` call per window size. A corner that leaves its tile keeps its input.

    Args:
        gray: the (H, W) grey image.
        corners: (M, 4, 2) the markers' corners (px), OpenCV's order.
        cells: cells across a marker, its black border included (markerSize + 2).
        camera: the camera that took the image.

    Returns:
        (M, 4, 2) refined corners (px).
    """
    M = len(corners)
    c = np.asarray(corners, float)
    # frontal px per cell: the longest side's
    cell = np.linalg.norm(c - np.roll(c, -1, axis=1), axis=2).max(axis=1) / cells
    win = np.maximum(np.rint(_WINDOW_CELLS * cell), 1).astype(int)
    h = int(win.max()) + 3  # tile half size: the window, cornerSubPix's border, a move
    c0, J, Q = _local_quadratic(_frontal_map(c, camera, cells * cell), cells * cell, h / 2)
    T = 2 * h + 1
    g = np.arange(T, dtype=float) - h
    off = np.stack(np.meshgrid(g, g), axis=-1).reshape(T * T, 2)  # (x, y), row by row
    sq = np.column_stack([off[:, 0] ** 2, off[:, 0] * off[:, 1], off[:, 1] ** 2])
    src = c0[:, :, None, :] + off @ J.transpose(0, 1, 3, 2) + sq @ Q  # (M, 4, T T, 2)
    # the mosaic: tile (m, k) at columns (4 m + k) T .. + T
    maps = src.reshape(M, 4, T, T, 2).transpose(2, 0, 1, 3, 4).reshape(T, 4 * M * T, 2)
    maps = maps.astype(np.float32)
    mosaic = cv2.remap(gray, maps[..., 0], maps[..., 1], cv2.INTER_CUBIC,
                       borderMode=cv2.BORDER_REPLICATE)
    start = np.column_stack([np.arange(4 * M) * T + h, np.full(4 * M, h)]).astype(np.float32)
    done = start.copy()
    per_corner = np.repeat(win, 4)
    for w in np.unique(win):
        sel = np.flatnonzero(per_corner == w)
        pts = start[sel].reshape(-1, 1, 2).copy()
        cv2.cornerSubPix(mosaic, pts, (int(w), int(w)), (-1, -1), _SUBPIX_CRITERIA)
        done[sel] = pts.reshape(-1, 2)
    moved = (done - start).astype(float).reshape(M, 4, 2)
    inside = np.all(np.abs(moved) <= (h - 1 - win)[:, None, None], axis=2)
    d2 = np.stack([moved[..., 0] ** 2, moved[..., 0] * moved[..., 1], moved[..., 1] ** 2], -1)
    out = c0 + (J @ moved[..., None])[..., 0] + (d2[..., None, :] @ Q)[..., 0, :]
    return np.where((inside & np.isfinite(out).all(axis=2))[..., None], out, c)


def diagonal_centers(corners: FloatArray, camera: CameraModel) -> FloatArray:
    """(M, 2) the intersections of each quad's diagonals on the unit sphere (px).

    A fisheye images a straight diagonal as a curve, so the intersection of the image
    diagonals is not the image of the centre; on the sphere it is: the centre's ray is
    (r0 x r2) x (r1 x r3) of the corners' rays r_i (the planes through the camera centre
    and each diagonal), projected back through the model. Exact for exact corners, but
    every corner's error moves it (:func:`square_centers`, which takes the same arguments
    and returns the same (M, 2) pixels).
    """
    rays = camera.unproject(np.asarray(corners, float).reshape(-1, 2))
    return camera.project(_diagonal_rays(rays.reshape(-1, 4, 3)))


def _diagonal_rays(r: FloatArray) -> FloatArray:
    """(M, 3) rays of the diagonals' intersection of (M, 4, 3) corner rays (forwards)."""
    c = np.cross(np.cross(r[:, 0], r[:, 2]), np.cross(r[:, 1], r[:, 3]))
    return c * np.sign(np.einsum("mi,mi->m", c, r.sum(axis=1)))[:, None]


#: The unit square's corners about its centre (marker frame, OpenCV's order, y down), z = 0.
_UNIT_SQUARE = np.column_stack([_SQUARE - 0.5, np.zeros(4)])
#: K of the unit-focal virtual camera (the closed-form pose of a square's homography).
_EYE3 = np.eye(3)
#: Step of the central differences of the lens's Jacobian at a marker's centre ray.
_JACOBIAN_STEP = 1e-4
#: Gauss-Newton steps of the square fit (from the homography's pose, it converges in 2-3).
_SQUARE_FIT_STEPS = 4


def _pose_of_square(p: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Poses of unit squares imaged exactly at (M, 4, 2) pinhole points ``p`` (unit focal).

    The 4-point homography (an 8 x 8 solve per quad), then r1, r2, t from its columns by
    Zhang's closed form (:func:`~calib_ros.core.pose.extrinsics_from_homographies`, K = I).

    Returns:
        (R (M, 3, 3), t (M, 3)).
    """
    M = len(p)
    s = _UNIT_SQUARE[:, :2]
    L = np.zeros((M, 8, 8))
    x, y = p[..., 0], p[..., 1]
    L[:, 0::2, 0:2] = s
    L[:, 0::2, 2] = 1.0
    L[:, 1::2, 3:5] = s
    L[:, 1::2, 5] = 1.0
    L[:, 0::2, 6:8] = -x[..., None] * s
    L[:, 1::2, 6:8] = -y[..., None] * s
    h = np.linalg.solve(L, p.reshape(M, 8, 1))[..., 0]
    H = np.concatenate([h, np.ones((M, 1))], axis=1).reshape(M, 3, 3)
    return extrinsics_from_homographies(_EYE3, H)


def square_centers(corners: FloatArray, camera: CameraModel) -> FloatArray:
    """(M, 2) centres of the squares fitted to each marker's corners (METHODS.md eq. 20g).

    The diagonals' intersection (:func:`diagonal_centers`) is exact for exact corners, but
    it follows every corner's error: where a neighbouring face of the plate hides part of a
    marker's corner (a plate's relief seen obliquely), the refined corner slides along an
    edge and the centre moves with it (``bench/bench_tracker_noise.py
    --fisheye 150 190 --alone 2``). Here the four corners are fitted by least squares with
    the image of a square of unit side (6 parameters for 8 coordinates; its size is the
    depth's gauge, so the refined corners' inset, a smaller square, does not move its
    centre), and the centre is that square's. Per marker, in the virtual pinhole camera
    along its mean corner ray, with the residuals in pixels through the lens's Jacobian A at
    that ray: r_j = A (p(R s_j + t) - p_j), started from the pose of the corners' exact
    homography, Gauss-Newton on R (left-multiplied) and t. Hand-written and batched over
    the markers (``cv2.solvePnP`` with ``SOLVEPNP_IPPE_SQUARE`` and ``solvePnPRefineLM``
    do this fit two calls per marker, several times the CPU); a marker
    whose fit is not finite or not in front keeps the diagonals' intersection.

    Args:
        corners: (M, 4, 2) corners (px), OpenCV's order.
        camera: the camera that took the image.

    Returns:
        (M, 2) centres (px).
    """
    r = camera.unproject(np.asarray(corners, float).reshape(-1, 2)).reshape(-1, 4, 3)
    z = r.sum(axis=1)
    ok = np.isfinite(z).all(axis=1)
    rays = _diagonal_rays(r)  # (kept where the fit fails)
    if not ok.any():
        return camera.project(rays)
    B, p = _virtual_views(r[ok])
    d = _JACOBIAN_STEP
    probe = np.array([[d, 0.0, 1.0], [-d, 0.0, 1.0], [0.0, d, 1.0], [0.0, -d, 1.0]])
    f = camera.project((probe @ B).reshape(-1, 3)).reshape(-1, 4, 2)
    A = np.stack([f[:, 0] - f[:, 1], f[:, 2] - f[:, 3]], axis=2) / (2 * d)  # (M, 2, 2)
    try:
        t = _fit_squares(p, A)
    except np.linalg.LinAlgError:  # a degenerate quad (a singular system) in the batch:
        t = np.full((len(p), 3), np.nan)  # one by one, so that only it is left out
        for m in range(len(p)):
            try:
                t[m] = _fit_squares(p[m:m + 1], A[m:m + 1])[0]
            except np.linalg.LinAlgError:
                continue
    with np.errstate(invalid="ignore"):
        fitted = np.einsum("mji,mj->mi", B, t)
        good = np.isfinite(fitted).all(axis=1) & (t[:, 2] > 0)
    rays[np.flatnonzero(ok)[good]] = fitted[good]
    return camera.project(rays)


def _fit_squares(p: FloatArray, A: FloatArray) -> FloatArray:
    """Centres of the unit squares fitted to pinhole points (METHODS.md eq. 20g).

    Gauss-Newton from :func:`_pose_of_square` on ``p`` (M, 4, 2), the residuals in pixels
    through the (M, 2, 2) lens Jacobians ``A``.

    Returns:
        (M, 3) the squares' centres t (the virtual cameras' frames).

    Raises:
        numpy.linalg.LinAlgError: a singular system (a degenerate quad).
    """
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        R, t = _pose_of_square(p)
        for _ in range(_SQUARE_FIT_STEPS):
            RS = _UNIT_SQUARE @ R.transpose(0, 2, 1)  # (M, 4, 3)
            X = RS + t[:, None]
            iz = 1.0 / X[..., 2]
            dp = np.zeros((*X.shape[:2], 2, 3))  # d p / d X
            dp[..., 0, 0] = dp[..., 1, 1] = iz
            dp[..., :, 2] = -X[..., :2] * (iz**2)[..., None]
            # d X / d (rotation, translation): -[R s_j]x and I
            dX = np.concatenate([-skew_rows(RS.reshape(-1, 3)).reshape(*RS.shape, 3),
                                 np.broadcast_to(np.eye(3), (*RS.shape, 3))], axis=3)
            J = (A[:, None] @ dp @ dX).reshape(-1, 8, 6)
            res = (A[:, None] @ (X[..., :2] * iz[..., None] - p)[..., None]).reshape(-1, 8)
            step = np.linalg.solve(J.transpose(0, 2, 1) @ J,
                                   -np.einsum("mki,mk->mi", J, res)[..., None])[..., 0]
            R = rotvec_to_matrix(step[:, :3]) @ R
            t = t + step[:, 3:]
    return t


# ----------------------------------------------------------------------------- dots


@dataclass(frozen=True, slots=True, eq=False)
class DotDetections:
    """Dots found in one image.

    Attributes:
        centers: (N, 2) windowed, background-free centroids (:func:`detect_dots`; px,
            (0, 0) = centre of the top-left pixel).
        areas_px: (N,) blob areas above the threshold (px).
        threshold: the grey level used (on the inverted image for dark dots).
        overflow: more blobs than ``max_dots`` were found (a noise-like image): none are
            returned.
    """

    centers: FloatArray
    areas_px: FloatArray
    threshold: float = 0.0
    overflow: bool = False

    def __len__(self) -> int:
        return len(self.centers)


#: Dots whose interior (pixels at least 1 px inside the threshold contour) has fewer pixels
#: than this get no gain slope (eq. 3e): on the 7-px dots of the 640x480 bench scenes its
#: noise costs more than the vignetting bias it removes.
DOT_GAIN_MIN_PIXELS = 50


def _dot_centres(gray: NDArray[np.uint8], labels: NDArray[np.integer], label: IntArray,
                 start: FloatArray, extent: FloatArray, *, n_iter: int = 2) -> FloatArray:
    """Windowed centroids of the background-free, gain-flattened dots (METHODS.md eq. 3e).

    Per dot, on the pixels of a patch that belong to no other blob: the background level
    B, the mean of the annulus R + 1.5 to R + 2.5 px about the start (R: the thresholded
    blob's half major axis from its second moments, so that a tilted disc is windowed
    whole), is removed (a fitted background plane was noisier on the bench scenes); the
    dot's relative gain slope g (vignetting, uneven light), fitted as a plane on the
    blob less its edge pixels, is divided out when they are at least
    :data:`DOT_GAIN_MIN_PIXELS`; the centre is
    then the fixed point of the centroid of V = (I - B) / (1 + g . dx) under a soft disc
    window W = clip(R + 2 - |x - c|, 0, 1) centred on it (``n_iter`` steps from
    ``start``). A window symmetric about the centre makes it unbiased for a symmetric dot
    whatever the left-over background level, and V keeps the whole edge profile: the
    (I - t) weights over the bounding box, cut at the threshold t, biased the centroid
    with the dot's sub-pixel phase (the same in both images of a point on a rig with
    horizontal rows) and the vignetting's slope pulled it towards the image centre
    (METHODS.md section 7a).

    Hand-written, batched over the dots of each patch size (OpenCV's moments are per
    image and have neither window nor planes).

    Args:
        gray: the (H, W) image (dots bright).
        labels: (H, W) connected-component labels of the thresholded image.
        label: (N,) each dot's label.
        start: (N, 2) starting centres (px).
        extent: (N,) half the larger side of each dot's bounding box (px).
        n_iter: window steps.

    Returns:
        (N, 2) centres (px).
    """
    out = np.empty_like(start)
    h_img, w_img = gray.shape
    half = 2 * np.ceil(0.5 * (extent + 3.0)).astype(np.int64)  # even: fewer patch sizes
    for h in np.unique(half):
        sel = np.flatnonzero(half == h)
        off = np.arange(-h, h + 1)
        ci = np.rint(start[sel]).astype(np.int64)
        X = np.broadcast_to(ci[:, 0, None, None] + off[None, None, :], (len(sel), 2 * h + 1,
                                                                          2 * h + 1))
        Y = np.broadcast_to(ci[:, 1, None, None] + off[None, :, None], X.shape)
        Xc, Yc = np.clip(X, 0, w_img - 1), np.clip(Y, 0, h_img - 1)
        lab = labels[Yc, Xc]
        ok = (X == Xc) & (Y == Yc) & ((lab == 0) | (lab == label[sel, None, None]))
        Ip = gray[Yc, Xc].astype(np.float64)
        cx, cy = start[sel, 0], start[sel, 1]
        dX, dY = X - cx[:, None, None], Y - cy[:, None, None]
        own = lab == label[sel, None, None]
        # R: the half major axis of the thresholded blob from its second moments (an
        # ellipse's variance along it is R^2 / 4, plus 1/12 from the pixels)
        n = own.sum((1, 2))
        mx, my = (own * dX).sum((1, 2)) / n, (own * dY).sum((1, 2)) / n
        sxx = (own * dX * dX).sum((1, 2)) / n - mx * mx
        syy = (own * dY * dY).sum((1, 2)) / n - my * my
        sxy = (own * dX * dY).sum((1, 2)) / n - mx * my
        lam = 0.5 * (sxx + syy) + np.sqrt(0.25 * (sxx - syy) ** 2 + sxy * sxy)
        ro = (2.0 * np.sqrt(np.maximum(lam - 1.0 / 12.0, 0.0)))[:, None, None]
        d2 = dX * dX + dY * dY
        ring = ok & (d2 >= (ro + 1.5) ** 2) & (d2 <= (ro + 2.5) ** 2)
        V = Ip - ((Ip * ring).sum((1, 2)) / np.maximum(ring.sum((1, 2)), 1))[:, None, None]
        inner = np.zeros(own.shape, bool)  # the interior: the blob less its edge pixels
        inner[:, 1:-1, 1:-1] = (own[:, 1:-1, 1:-1] & own[:, :-2, 1:-1] & own[:, 2:, 1:-1]
                                & own[:, 1:-1, :-2] & own[:, 1:-1, 2:])
        V *= ok
        big = inner.sum((1, 2)) >= DOT_GAIN_MIN_PIXELS
        if big.any():
            # the gain plane V ~ p0 + p1 dx + p2 dy on the interior: its normal equations,
            # solved batched (hand-written: one lstsq per dot costs more than the centroid)
            m, x, y, v = inner[big], dX[big], dY[big], V[big]
            mx, my = m * x, m * y
            sx, sy = mx.sum((1, 2)), my.sum((1, 2))
            sxy = (mx * y).sum((1, 2))
            M = np.stack([np.stack([m.sum((1, 2)), sx, sy], -1),
                          np.stack([sx, (mx * x).sum((1, 2)), sxy], -1),
                          np.stack([sy, sxy, (my * y).sum((1, 2))], -1)], -2)
            rhs = np.stack([(m * v).sum((1, 2)), (mx * v).sum((1, 2)), (my * v).sum((1, 2))],
                           -1)
            p = np.linalg.solve(M, rhs[..., None])[..., 0]
            g = np.where(p[:, :1] > 0, p[:, 1:] / np.where(p[:, :1] > 0, p[:, :1], 1.0), 0.0)
            V[big] /= 1.0 + g[:, 0, None, None] * x + g[:, 1, None, None] * y
        for _ in range(n_iter):
            dX, dY = X - cx[:, None, None], Y - cy[:, None, None]
            w = V * np.clip(ro + 2.0 - np.sqrt(dX * dX + dY * dY), 0.0, 1.0)
            s = w.sum((1, 2))
            cx, cy = (w * X).sum((1, 2)) / s, (w * Y).sum((1, 2)) / s
        out[sel, 0], out[sel, 1] = cx, cy
    return out


def disc_image_offset(camera: CameraModel, uv: FloatArray, area_px: FloatArray) -> FloatArray:
    """The centroid of a round marker's image minus the image of its centre (METHODS eq. 3f).

    A disc facing the camera (or a sphere: its outline is the same cone of rays) of angular
    radius beta is imaged as a region whose centroid is not the image of its centre: the
    projection's second-order term across the dot (perspective: f beta^2 sec^2(a) tan(a)
    outward for a pinhole at a off the axis; the lens distortion's curvature). Per dot, the
    outline of a cone of small half-angle rho0 about the ray of ``uv`` is projected (48
    points), its polygon's area A0 and centroid offset g0 taken (shoelace formula); the cone
    of the dot's area ``area_px`` has rho^2 = rho0^2 area / A0, and the offset, second order
    in rho, is g0 area / A0. Hand-written: OpenCV has no lens-aware region centroid.

    Args:
        camera: the camera of the image.
        uv: (N, 2) dot centroids (px).
        area_px: (N,) their image areas (px^2).

    Returns:
        (N, 2) offsets (px) to subtract from the centroids; 0 where a ray, area or
        projection is not finite.
    """
    uv = np.asarray(uv, float).reshape(-1, 2)
    if camera.is_fisheye:
        n = camera.unproject(uv)
    else:  # (OpenCV's few iterations: the offset varies slowly, a ray near the dot's will do)
        xy = cv2.undistortPoints(uv.reshape(-1, 1, 2), camera.K, camera.D).reshape(-1, 2)
        n = np.column_stack([xy, np.ones(len(xy))])
        n /= np.linalg.norm(n, axis=1, keepdims=True)
    ok = np.isfinite(n).all(axis=1) & np.isfinite(area_px) & (area_px > 0)
    out = np.zeros_like(uv)
    if not ok.any():
        return out
    n = n[ok]
    e1, e2 = perpendicular_axes(n)
    rho0 = 1e-3
    t = np.linspace(0.0, 2.0 * np.pi, 48, endpoint=False)
    ring = n[:, None] + rho0 * (np.cos(t)[None, :, None] * e1[:, None]
                                + np.sin(t)[None, :, None] * e2[:, None])
    q = camera.project(ring.reshape(-1, 3)).reshape(len(n), len(t), 2)
    c = camera.project(n)
    x, y = q[..., 0] - c[:, None, 0], q[..., 1] - c[:, None, 1]  # about the centre's image
    x1, y1 = np.roll(x, -1, axis=1), np.roll(y, -1, axis=1)
    cross = x * y1 - x1 * y
    A0 = 0.5 * cross.sum(1)
    with np.errstate(divide="ignore", invalid="ignore"):
        g0 = np.stack([((x + x1) * cross).sum(1), ((y + y1) * cross).sum(1)], -1) \
            / (6 * A0[:, None])
        g = g0 * (area_px[ok] / np.abs(A0))[:, None]
    out[ok] = np.where(np.isfinite(g), g, 0.0)
    return out


def detect_dots(image: NDArray[np.generic], *, polarity: str = "bright",
                min_area_px: int = 6, max_area_px: int = 5000, min_contrast: float = 40.0,
                threshold: float | None = None, min_fill: float = 0.45,
                max_aspect: float = 2.5, max_dots: int = 200,
                camera: CameraModel | None = None) -> DotDetections:
    """Bright (or dark) round blobs with sub-pixel centres.

    The threshold (default) is halfway between the image's median grey level (the scene)
    and its brightest pixel; blobs are 8-connected components above it whose area, fill
    ratio (area / bounding box) and aspect ratio look like a dot. The centre is the
    windowed centroid of the dot with its local background plane removed and its gain
    slope divided out (:func:`_dot_centres`, METHODS.md eq. 3e), started from the
    component's centroid.

    Args:
        image: grey or BGR image (uint8).
        polarity: ``bright`` (light dots on darker surroundings) or ``dark``.
        min_area_px: smallest accepted blob area (px).
        max_area_px: largest accepted blob area (px).
        min_contrast: no dots when the brightest pixel is less than this above the median
            (an empty image gives no false dots).
        threshold: fixed grey level instead of the automatic one.
        min_fill: smallest area / bounding-box area (a disc is pi / 4).
        max_aspect: largest bounding-box aspect ratio.
        max_dots: more accepted blobs than this means a noise-like image (no dots are
            returned, ``overflow`` is set): matching them would be quadratic in their number.
        camera: the image's camera: each centroid is then moved to the image of the dot's
            centre (:func:`disc_image_offset`, METHODS.md eq. 3f); None: the centroids.

    Returns:
        DotDetections sorted by row then column.
    """
    if polarity not in ("bright", "dark"):
        raise InputError(f"polarity must be 'bright' or 'dark', got {polarity!r}")
    gray = _gray(image)
    if polarity == "dark":
        gray = 255 - gray
    med = float(np.median(gray[::8, ::8]))
    peak = float(gray.max())
    if threshold is None:
        if peak - med < min_contrast:
            return DotDetections(np.zeros((0, 2)), np.zeros(0), peak)
        t = 0.5 * (med + peak)
    else:
        t = float(threshold)
    # (gray > t: for 8-bit images OpenCV compares with floor(t), the same test)
    mask = cv2.threshold(gray, t, 1, cv2.THRESH_BINARY)[1]
    _, labels, stats, centroids = cv2.connectedComponentsWithStats(mask, connectivity=8)
    w, h, area = (stats[1:, i].astype(np.int64)
                  for i in (cv2.CC_STAT_WIDTH, cv2.CC_STAT_HEIGHT, cv2.CC_STAT_AREA))
    keep = (min_area_px <= area) & (area <= max_area_px) & (area >= min_fill * w * h)
    keep &= np.maximum(w, h) <= max_aspect * np.minimum(w, h)
    k = np.flatnonzero(keep)
    if len(k) > max_dots:
        return DotDetections(np.zeros((0, 2)), np.zeros(0), t, True)
    if not len(k):
        return DotDetections(np.zeros((0, 2)), np.zeros(0), t)
    a = area[k].astype(np.float64)
    c = _dot_centres(gray, np.asarray(labels), k + 1, centroids[1:][k].astype(np.float64),
                     0.5 * np.maximum(w[k], h[k]))
    if camera is not None:
        c = c - disc_image_offset(camera, c, a)
    order = np.lexsort((c[:, 0], c[:, 1]))
    return DotDetections(c[order], a[order], t)


# ----------------------------------------------------------------------------- matching


@dataclass(frozen=True, slots=True, eq=False)
class StereoCandidates:
    """Left/right dot pairs compatible with the epipolar geometry.

    Attributes:
        left: (K,) index into the left dots.
        right: (K,) index into the right dots.
        dy_px: (K,) rectified row difference (px).
        disparity_px: (K,) rectified x_left - x_right (px), positive.
    """

    left: IntArray
    right: IntArray
    dy_px: FloatArray
    disparity_px: FloatArray

    def __len__(self) -> int:
        return len(self.left)


@njit("float64[:, ::1](float64[:, ::1], float64[::1], float64[::1], float64[:, ::1], "
      "float64[:, ::1])", cache=True, nogil=True,
      error_model="numpy")
def _rectified_kernel(uv: FloatArray, lens: FloatArray, k: FloatArray, R_rect: FloatArray,
                      P3: FloatArray) -> FloatArray:
    """Raw pixels of one zero-skew pinhole camera to rectified pixels (:meth:`rectified`).

    ``core.stereo.rectify_points``, compiled: the lens model inverted by Newton's method on
    the pixel (``core.camera.undistort_normalized``'s iteration: at most 20 steps, none once
    the residual is below 1e-14 in normalized units; NaN where it is not invertible, a
    residual above 1e-9), the ray [x, y, 1] turned by ``R_rect`` and projected by
    ``P3`` (METHODS.md section 1; the lens by ``_lens_pixel_kernel``). Hand-written loops:
    numpy's per-call cost on a frame's few dots exceeded the arithmetic.

    Args:
        uv: (N, 2) raw pixels.
        lens: (4,) fx, fy, cx, cy.
        k: (8,) distortion coefficients.
        R_rect: (3, 3) rectifying rotation.
        P3: (3, 3) the rectified projection's first three columns.

    Returns:
        (N, 2) rectified pixels; NaN where the lens is not invertible or the ray is at or
        behind the rectified camera's plane.
    """
    fx, fy, cx, cy = lens[0], lens[1], lens[2], lens[3]
    out = np.empty((uv.shape[0], 2))
    for i in range(uv.shape[0]):
        u, v = uv[i, 0], uv[i, 1]
        x, y = (u - cx) / fx, (v - cy) / fy
        for _ in range(20):
            pu, pv, a00, a01, a10, a11 = _lens_pixel_kernel(x, y, fx, fy, cx, cy, k)
            d0, d1 = u - pu, v - pv
            if abs(d0) < 1e-14 * fx and abs(d1) < 1e-14 * fy:
                break
            det = a00 * a11 - a01 * a10  # A^-1 (u - pi(x)) by Cramer's rule
            x += (a11 * d0 - a01 * d1) / det
            y += (a00 * d1 - a10 * d0) / det
        pu, pv, _, _, _, _ = _lens_pixel_kernel(x, y, fx, fy, cx, cy, k)
        if not (abs(u - pu) <= 1e-9 * fx and abs(v - pv) <= 1e-9 * fy):
            out[i, 0] = out[i, 1] = np.nan
            continue
        r0 = R_rect[0, 0] * x + R_rect[0, 1] * y + R_rect[0, 2]
        r1 = R_rect[1, 0] * x + R_rect[1, 1] * y + R_rect[1, 2]
        r2 = R_rect[2, 0] * x + R_rect[2, 1] * y + R_rect[2, 2]
        p0 = P3[0, 0] * r0 + P3[0, 1] * r1 + P3[0, 2] * r2
        p1 = P3[1, 0] * r0 + P3[1, 1] * r1 + P3[1, 2] * r2
        p2 = P3[2, 0] * r0 + P3[2, 1] * r1 + P3[2, 2] * r2
        if p2 > 0:
            out[i, 0], out[i, 1] = p0 / p2, p1 / p2
        else:
            out[i, 0] = out[i, 1] = np.nan
    return out


class EpipolarMatcher:
    """Pairs left and right points along epipolar lines (rectified rows) or curves.

    With a fisheye (``equidistant``) camera the pairs are along epipolar curves: the test
    is then on the unprojected unit rays (:meth:`CameraModel.unproject`, any angle, beyond
    90 degrees too), not on a rectified pinhole image, which loses every ray at or beyond
    its own 90 degrees and stretches pixel errors by tan towards its edges.

    Args:
        left: left camera model.
        right: right camera model.
        R: (3, 3) rotation of the stereo extrinsics, x_right = R x_left + T.
        T: (3,) translation of the stereo extrinsics (m).
        tol_px: largest |y_left - y_right| after rectification (px).
        min_disparity_px: smallest disparity (px); points in front of the rig have a
            positive one (CALIB_ZERO_DISPARITY rectification).
        max_disparity_px: largest disparity (px), e.g. from the nearest working depth
            (f B / Z_min); None: no limit.
    """

    def __init__(self, left: CameraModel, right: CameraModel, R: FloatArray, T: FloatArray, *,
                 tol_px: float = 2.0, min_disparity_px: float = 0.5,
                 max_disparity_px: float | None = None) -> None:
        if not tol_px > 0:
            raise InputError(f"epipolar tolerance must be > 0 px, got {tol_px}")
        self.left, self.right = left, right
        self.rect = rectify(left, right, R, T, alpha=1.0)
        self.R = np.asarray(R, float).reshape(3, 3)
        self.T = np.asarray(T, float).reshape(3)
        self.on_rays = left.is_fisheye or right.is_fisheye
        # the zero-skew pinholes' rectification compiled (_rectified_kernel); a skewed one
        # keeps core.stereo.rectify_points
        self._compiled = not self.on_rays and left.skew == 0.0 and right.skew == 0.0
        lens, k = lens_arrays((left, right))
        self._lens = [(lens[i], k[i], np.ascontiguousarray(Rr, float),
                       np.ascontiguousarray(np.asarray(Pr, float)[:, :3]))
                      for i, Rr, Pr in ((0, self.rect.R1, self.rect.P1),
                                        (1, self.rect.R2, self.rect.P2))]
        self.tol_px = float(tol_px)
        self.min_disparity_px = float(min_disparity_px)
        self.max_disparity_px = None if max_disparity_px is None else float(max_disparity_px)

    def rectified(self, uv_left: FloatArray, uv_right: FloatArray
                  ) -> tuple[FloatArray, FloatArray]:
        """Raw pixels to rectified pixels.

        Args:
            uv_left: (N, 2) raw left pixels.
            uv_right: (M, 2) raw right pixels.

        Returns:
            (N, 2) and (M, 2) rectified pixels.
        """
        if self._compiled:
            return (_rectified_kernel(np.ascontiguousarray(uv_left, float).reshape(-1, 2),
                                      *self._lens[0]),
                    _rectified_kernel(np.ascontiguousarray(uv_right, float).reshape(-1, 2),
                                      *self._lens[1]))
        rl = rectify_points(self.left, self.rect.R1, self.rect.P1, np.reshape(uv_left, (-1, 2))) \
            if len(uv_left) else np.zeros((0, 2))
        rr = rectify_points(self.right, self.rect.R2, self.rect.P2,
                            np.reshape(uv_right, (-1, 2))) if len(uv_right) else np.zeros((0, 2))
        return rl, rr

    def candidates(self, uv_left: FloatArray, uv_right: FloatArray) -> StereoCandidates:
        """Every left/right pair within the row tolerance and disparity range.

        Fisheye cameras: :meth:`ray_offsets` gives ``dy_px`` and ``disparity_px``.

        Args:
            uv_left: (N, 2) raw left pixels.
            uv_right: (M, 2) raw right pixels.

        Returns:
            The candidate pairs (left and right indices, row offsets and disparities).
        """
        if self.on_rays:
            dy, disp = self.ray_offsets(uv_left, uv_right)
            return self._select(dy, disp)
        rl, rr = self.rectified(uv_left, uv_right)
        if not len(rl) or not len(rr):
            z = np.zeros(0, np.int64)
            return StereoCandidates(z, z.copy(), np.zeros(0), np.zeros(0))
        dy = rl[:, None, 1] - rr[None, :, 1]
        disp = rl[:, None, 0] - rr[None, :, 0]
        return self._select(dy, disp)

    def ray_offsets(self, uv_left: FloatArray, uv_right: FloatArray
                    ) -> tuple[FloatArray, FloatArray]:
        """Epipolar offset and parallax of every left/right pair, on unit rays.

        A left ray r_l seen from the right camera (R r_l) and the baseline T span the
        epipolar plane of normal n = T x R r_l / |T x R r_l| (x_right = R x_left + T, so the
        left centre is at T in the right frame); a right ray r_r of the same point lies in
        it (the coplanarity of the two rays and the baseline, r_r . (T x R r_l) = 0: the
        epipolar constraint on rays instead of pixels). Both angles are given in px at the
        right camera's focal ``fx`` (the equidistant model's px per radian on the axis).

        Args:
            uv_left: (N, 2) left pixels.
            uv_right: (M, 2) right pixels.

        Returns:
            (dy_px, disparity_px), each (N, M): ``fx * asin(n . r_r)``, the right ray's
            angle off the plane, and ``fx * angle(R r_l, r_r)`` signed positive for a point
            in front of both cameras (the right ray turned from R r_l away from T); NaN for
            pixels that have no ray.
        """
        ul, ur = np.reshape(uv_left, (-1, 2)), np.reshape(uv_right, (-1, 2))
        if not len(ul) or not len(ur):
            return np.zeros((len(ul), len(ur))), np.zeros((len(ul), len(ur)))
        rl = self.left.unproject(np.asarray(ul, float))
        rr = self.right.unproject(np.asarray(ur, float))
        with np.errstate(divide="ignore", invalid="ignore"):
            a = rl @ self.R.T
            a /= np.linalg.norm(a, axis=1, keepdims=True)
            rr = rr / np.linalg.norm(rr, axis=1, keepdims=True)
            n = np.cross(self.T, a)
            n /= np.linalg.norm(n, axis=1, keepdims=True)
            off = n @ rr.T  # (N, M) sine of the right ray's angle off the epipolar plane
            turn = -np.einsum("nmk,nk->nm", np.cross(a[:, None, :], rr[None, :, :]), n)
            f = float(self.right.fx)
            return (f * np.arcsin(np.clip(off, -1.0, 1.0)),
                    f * np.arctan2(turn, a @ rr.T))

    def _select(self, dy: FloatArray, disp: FloatArray) -> StereoCandidates:
        """The pairs of (N, M) offsets within the row tolerance and disparity range."""
        ok = (np.abs(dy) <= self.tol_px) & (disp >= self.min_disparity_px)
        ok &= np.isfinite(dy) & np.isfinite(disp)
        if self.max_disparity_px is not None:
            ok &= disp <= self.max_disparity_px
        i, j = np.nonzero(ok)
        return StereoCandidates(i.astype(np.int64), j.astype(np.int64), dy[i, j], disp[i, j])


# ----------------------------------------------------------------------------- labelling


@dataclass(frozen=True, slots=True, eq=False)
class DotLabelling:
    """Assignment of triangulated candidates to one body's model points.

    Attributes:
        body_index: index of the body in the list given to :func:`label_dots`.
        model_index: (k,) model point indices (the body's dot ids).
        point_index: (k,) indices into the candidate points, same order.
        rms_m: RMS of the distance mismatches |d_measured - d_model| over the used pairs.
    """

    body_index: int
    model_index: IntArray
    point_index: IntArray
    rms_m: float


@njit("int64(float64[:, ::1], float64[:, ::1], float64[:, ::1], int64[::1], int64[::1], "
      "int64[::1], int64, int64[::1], int64[::1], int64, int64, int64)", cache=True,
      nogil=True, error_model="numpy")
def _next_candidate_kernel(D_model: FloatArray, D_meas: FloatArray, tol: FloatArray,
                           left: IntArray, right: IntArray, cand: IntArray, C: int,
                           ak: IntArray, am: IntArray, n: int, k: int, c: int) -> int:
    """The first candidate position from ``c`` that model point ``k`` may take.

    One node's children in :func:`_best_assignment_kernel`: a candidate fits when its
    distance to each of the ``n`` assigned ones (model points ``ak``, candidate positions
    ``am`` into ``cand``) is within ``tol`` of the model's and it shares neither dot with
    them. Hand-written loops: a kernel's helper (see there).

    Returns:
        The position (``c`` itself when ``c >= C``; ``C``: none left).
    """
    while c < C:
        i = cand[c]
        ok = True
        for q in range(n):
            m = cand[am[q]]
            if (left[m] == left[i] or right[m] == right[i]
                    or not abs(D_meas[m, i] - D_model[k, ak[q]]) <= tol[m, i]):
                ok = False
                break
        if ok:
            return c
        c += 1
    return c


@njit("Tuple((int64, float64, boolean))(float64[:, ::1], float64[:, ::1], float64[:, ::1], "
      "int64[::1], int64[::1], int64[::1], int64, int64, int64[::1], int64[::1])",
      cache=True, nogil=True,
      error_model="numpy")
def _best_assignment_kernel(D_model: FloatArray, D_meas: FloatArray, tol: FloatArray,
                            left: IntArray, right: IntArray, cand: IntArray,
                            min_points: int, max_nodes: int, best_model: IntArray,
                            best_point: IntArray) -> tuple[int, float, bool]:
    """Interpretation tree: model point k -> candidate i or none, distances within tol.

    The labelling of METHODS.md section 7 (dots told apart by their inter-marker
    distances): depth first over the model points, each given every available candidate
    (lowest index first) whose distance to each candidate already assigned matches the
    model distance (``|D_meas - D_model| <= tol``) and that shares neither dot with them,
    then none; the best assignment has the most points, then the smallest sum of squared
    distance mismatches (the first found on a tie). Hand-written loops with an explicit
    stack in place of the recursion of Python bitsets it replaced (a body's search visits
    some fifty nodes a frame, each a few operations: the interpreter's cost was all of it).

    Args:
        D_model: (N, N) model distances (m).
        D_meas: (P, P) measured candidate distances (m).
        tol: (P, P) tolerance per candidate pair (m).
        left: (P,) left dot of each candidate.
        right: (P,) right dot of each candidate.
        cand: the candidates that may be assigned, ascending.
        min_points: fewest assigned points of an accepted assignment.
        max_nodes: search budget (nodes).
        best_model: (N,) out: the model points of the best assignment (first ``count``).
        best_point: (N,) out: their candidates, same order.

    Returns:
        ``(count, sse, complete)``: the best assignment's size (0: none), its sum of
        squared distance mismatches, and whether the search was exhaustive (False when
        the ``max_nodes`` budget cut it short).
    """
    N = D_model.shape[0]
    C = cand.shape[0]
    ak = np.empty(N, np.int64)  # the assigned (model point, candidate position) pairs
    am = np.empty(N, np.int64)
    nxt = np.zeros(N + 1, np.int64)  # per level: next candidate position; C: none; C + 1: done
    took = np.zeros(N + 1, np.bool_)  # per level: its child assigned a candidate
    sse_at = np.zeros(N + 2)
    best_n = 0
    best_neg = -np.inf  # -(sum of squares) of the best, as the Python key (count, -sse)
    nodes = 0
    n = 0
    k = 0
    entering = True
    while True:
        if entering:  # a node at level k with n assigned and sse_at[k]
            nodes += 1
            if nodes > max_nodes:
                return best_n, -best_neg, False
            if n + (N - k) < max(min_points, best_n):
                entering = False  # cannot beat the best (or reach min_points)
            elif k == N:
                neg = -sse_at[k]
                if n >= min_points and (n > best_n or (n == best_n and neg > best_neg)):
                    best_n, best_neg = n, neg
                    for q in range(n):
                        best_model[q] = ak[q]
                        best_point[q] = cand[am[q]]
                entering = False
            else:
                nxt[k] = 0
        if not entering:  # back to the parent
            k -= 1
            if k < 0:
                break
            if took[k]:
                n -= 1
        # resume level k: its next child
        c = _next_candidate_kernel(D_model, D_meas, tol, left, right, cand, C, ak, am, n, k,
                                   nxt[k])
        if c < C:
            e = 0.0
            for q in range(n):
                d = D_meas[cand[c], cand[am[q]]] - D_model[k, ak[q]]
                e += d * d
            nxt[k] = c + 1
            took[k] = True
            ak[n] = k
            am[n] = c
            n += 1
            sse_at[k + 1] = sse_at[k] + e
            k += 1
            entering = True
        elif c == C:
            nxt[k] = C + 1  # model point k not seen
            took[k] = False
            sse_at[k + 1] = sse_at[k]
            k += 1
            entering = True
        else:
            entering = False
    return best_n, -best_neg, nodes <= max_nodes


def _best_assignment(D_model: FloatArray, D_meas: FloatArray, tol: FloatArray,
                     left: IntArray, right: IntArray, available: NDArray[np.bool_],
                     min_points: int, max_nodes: int
                     ) -> tuple[IntArray, IntArray, float, bool]:
    """The best assignment of one body (:func:`_best_assignment_kernel`).

    Returns:
        ``(model_index, point_index, rms, complete)``: the best assignment's model points
        and candidates, the RMS of its distance mismatches (0 with fewer than two points),
        and whether the search was exhaustive.
    """
    N = len(D_model)
    mi = np.empty(N, np.int64)
    pi = np.empty(N, np.int64)
    count, sse, complete = _best_assignment_kernel(
        np.ascontiguousarray(D_model, float), D_meas, tol, left, right, np.flatnonzero(available),
        min_points, max_nodes, mi, pi)
    n_pairs = count * (count - 1) / 2
    rms = float(np.sqrt(sse / n_pairs)) if n_pairs else 0.0
    return mi[:count], pi[:count], rms, complete


def label_dots(points: FloatArray, models: Sequence[FloatArray], *, left: IntArray,
               right: IntArray, tol_m: float | FloatArray, min_points: int = 3,
               max_nodes: int = 20000) -> list[DotLabelling]:
    """Label triangulated dot candidates with bodies by their inter-marker distances.

    Bodies are labelled best first (most points, then smallest distance error); the
    candidates (and their left and right dots) a body takes are not offered to the others.

    Args:
        points: (P, 3) triangulated candidates (m).
        models: per body its (N_b, 3) model points (m).
        left: (P,) left dot index of each candidate (a dot is used once).
        right: (P,) right dot index of each candidate (a dot is used once).
        tol_m: tolerance on a distance (m): a number, or a (P, P) matrix per candidate pair
            (e.g. k sigma of the distance from the point covariances).
        min_points: a body needs at least this many labelled dots.
        max_nodes: search budget per body (a guard against pathological scenes).

    Returns:
        One DotLabelling per body that could be labelled (in body order).
    """
    P = len(points)
    pts = np.asarray(points, float).reshape(-1, 3)
    D_meas = np.linalg.norm(pts[:, None] - pts[None], axis=2) if P else np.zeros((0, 0))
    tol = np.broadcast_to(np.asarray(tol_m, float), (P, P)).copy()  # C order, writable
    available = np.ones(P, bool)
    left = np.ascontiguousarray(left, np.int64)
    right = np.ascontiguousarray(right, np.int64)
    todo = list(range(len(models)))
    out: list[DotLabelling] = []
    D_models = [np.linalg.norm(m[:, None] - m[None], axis=2) for m in models]
    # A body's exhaustive best assignment stays its best while all its candidates remain
    # available (taking candidates away only shrinks the search space, and the depth-first
    # order that breaks ties is unchanged): it is searched again only when another body
    # took one of them.
    cache: dict[int, tuple[IntArray, IntArray, float, bool]] = {}
    while todo and available.sum() >= min_points:
        results = []
        for b in todo:
            hit = cache.get(b)
            if hit is None or not hit[3] or not available[hit[1]].all():
                hit = _best_assignment(D_models[b], D_meas, tol, left, right, available,
                                       min_points, max_nodes)
                cache[b] = hit
            mi, pi, rms, _ = hit
            if len(mi):
                results.append(((-len(mi), rms), b, mi, pi, rms))
        if not results:
            break
        _, b, mi, pi, rms = min(results, key=lambda r: r[0])
        out.append(DotLabelling(b, mi, pi, rms))
        todo.remove(b)
        used_l, used_r = set(left[pi].tolist()), set(right[pi].tolist())
        available &= ~np.isin(left, list(used_l)) & ~np.isin(right, list(used_r))
    return sorted(out, key=lambda lab: lab.body_index)


__all__ = [
    "CHI2_1_MEDIAN",
    "DotDetections",
    "DotLabelling",
    "EpipolarMatcher",
    "FiducialDetections",
    "StereoCandidates",
    "detect_dots",
    "detect_fiducials",
    "diagonal_centers",
    "disc_image_offset",
    "label_dots",
    "refine_in_marker_frame",
    "square_centers",
]
