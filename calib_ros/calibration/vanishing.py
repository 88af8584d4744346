"""Vanishing points of chessboard corner grids and Caprile & Torre calibration.

METHODS.md sections 5 and 6.

1. :func:`fit_line`: total-least-squares lines l = (a, b, c), a^2 + b^2 = 1, through
   each row, column, diagonal and anti-diagonal of a corner grid (not v = a u + b,
   which fails for vertical lines; METHODS.md 6.2).
2. :func:`vanishing_point`: the optimal vanishing point of a family of lines. It is
   parametrized as a unit 3-vector (a direction on the sphere, updated in its local
   tangent plane) of a conditioned image frame, so that near-parallel families (points
   at 1e4 px and beyond, or at infinity) stay well conditioned (METHODS.md 6.3). The
   point-line distances minimized are those of every corner to the line through the
   vanishing point and its line's centroid: pixels, finite for a point at infinity,
   and the maximum-likelihood estimate for isotropic corner noise. (The distance of the
   vanishing point itself to each fitted line, METHODS.md 6.3 read literally, grows
   without bound as the point recedes, so it cannot be minimized on the sphere; it is
   :func:`line_distances_px`, the objective of the thesis's solver experiment in
   ``bench/bench_vanishing.py``.)
3. Caprile & Torre (METHODS.md 5): principal point as the orthocenter of three
   orthogonal vanishing points, f from an orthogonal pair; from several board images the
   least-squares combination of the orthogonality constraints rows/columns and
   diagonals/anti-diagonals (:func:`intrinsics_from_vanishing`).
4. Rotation from the vanishing points, translation from the known square size
   (:func:`pose_from_vanishing`); stereo R_B = R_r R_l^T, T_B = T_r - R_B T_l and the
   refinement by the adjacent-corner distance criterion (METHODS.md 6.5,
   :func:`refine_stereo_adjacent`).

Grids are (rows, cols, 2) arrays of pixels: ``grid[i, j]`` is the corner at board
coordinates (j * square, i * square, 0) (the corner order of
:mod:`calib_ros.core.targets`); board +x runs along a row, +y along a column.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from calib_ros.core.camera import CameraModel
from calib_ros.core.errors import (
    DegenerateGeometryError,
    InputError,
    NotEnoughPointsError,
    NotEnoughViewsError,
    SolverError,
)
from calib_ros.core.rotation import matrix_to_rotvec, orthonormalize, rotvec_to_matrix
from calib_ros.core.triangulate import triangulate_linear

FloatArray = NDArray[np.float64]

FAMILIES = ("rows", "columns", "diagonals", "antidiagonals")
#: |w| / |(x, y)| below which a homogeneous vanishing point counts as at infinity.
INFINITY_RATIO = 1e-12


# --------------------------------------------------------------------------- lines


@dataclass(frozen=True, slots=True, eq=False)
class FittedLine:
    """A total-least-squares line.

    Attributes:
        line: (3,) homogeneous line (a, b, c), a^2 + b^2 = 1: a u + b v + c = 0 (px).
        centroid: (2,) centroid of the points (px).
        rms_px: RMS orthogonal distance of the points to the line (px).
        n_points: number of points.
    """

    line: FloatArray
    centroid: FloatArray
    rms_px: float
    n_points: int


def fit_line(points: FloatArray) -> FittedLine:
    """Total-least-squares line through (N, 2) points (METHODS.md 6.2).

    The normal (a, b) is the right singular vector of the centred points for the
    smallest singular value, so vertical lines are as good as any other.

    Raises:
        NotEnoughPointsError: fewer than 2 points.
        DegenerateGeometryError: all points coincide.
    """
    P = np.asarray(points, float).reshape(-1, 2)
    if len(P) < 2:
        raise NotEnoughPointsError(f"a line needs at least 2 points, got {len(P)}")
    m = P.mean(axis=0)
    _, sv, Vt = np.linalg.svd(P - m, full_matrices=False)
    if not sv[0] > 0:
        raise DegenerateGeometryError("all points of a line coincide; no direction")
    n = Vt[-1]
    if n[0] < 0 or (n[0] == 0 and n[1] < 0):
        n = -n
    rms = float(sv[-1] / np.sqrt(len(P))) if len(sv) > 1 else 0.0
    return FittedLine(np.array([n[0], n[1], -n @ m]), m, rms, len(P))


@dataclass(frozen=True, slots=True, eq=False)
class GridFamilies:
    """Corner sequences of a grid, one (N_i, 2) array per line, by family."""

    rows: tuple[FloatArray, ...]
    columns: tuple[FloatArray, ...]
    diagonals: tuple[FloatArray, ...]
    antidiagonals: tuple[FloatArray, ...]

    def family(self, name: str) -> tuple[FloatArray, ...]:
        """The lines of family ``name`` (one of :data:`FAMILIES`); InputError for another."""
        if name not in FAMILIES:
            raise InputError(f"unknown line family {name!r}; use one of {FAMILIES}")
        return getattr(self, name)


def check_grid(grid: FloatArray) -> FloatArray:
    """Validate a (rows, cols, 2) corner grid of finite pixels."""
    g = np.asarray(grid, float)
    if g.ndim != 3 or g.shape[2] != 2 or g.shape[0] < 2 or g.shape[1] < 2:
        raise InputError(f"a corner grid must be shaped (rows >= 2, cols >= 2, 2), got {g.shape}")
    if not np.isfinite(g).all():
        raise InputError("the corner grid contains NaN or Inf; pass complete detections")
    return g


def grid_families(grid: FloatArray, *, min_points: int = 3) -> GridFamilies:
    """Rows, columns, diagonals (i - j const) and anti-diagonals (i + j const) of a grid.

    Args:
        grid: (rows, cols, 2) corners (px).
        min_points: shortest line kept (diagonals near the grid's corners are short).
    """
    g = check_grid(grid)
    R, C = g.shape[:2]

    def keep(seq: list[FloatArray]) -> tuple[FloatArray, ...]:
        return tuple(s for s in seq if len(s) >= min_points)

    rows = keep([g[i] for i in range(R)])
    cols = keep([g[:, j] for j in range(C)])
    diag = keep([np.diagonal(g, offset=k, axis1=0, axis2=1).T for k in range(-(R - 1), C)])
    flipped = g[:, ::-1]  # i + j = const on g is a diagonal of the column-flipped grid
    anti = keep([np.diagonal(flipped, offset=k, axis1=0, axis2=1).T
                 for k in range(-(R - 1), C)])
    return GridFamilies(rows, cols, diag, anti)


def line_distances_px(lines: FloatArray, point_px: FloatArray) -> FloatArray:
    """(L,) signed distances |l . [v; 1]| / sqrt(a^2 + b^2) of a point to L lines (px).

    The objective of METHODS.md 6.3 read literally (with the square root the thesis's
    code omits); used by the solver benchmark.
    """
    L = np.asarray(lines, float)
    p = np.asarray(point_px, float)
    return (L[:, 0] * p[0] + L[:, 1] * p[1] + L[:, 2]) / np.hypot(L[:, 0], L[:, 1])


# ---------------------------------------------------------------- vanishing points


@dataclass(frozen=True, slots=True, eq=False)
class VanishingPoint:
    """Vanishing point of a family of image lines.

    Attributes:
        homogeneous: (3,) unit vector (x, y, w) in homogeneous pixel coordinates, w >= 0;
            w = 0 for a point at infinity (parallel image lines).
        rms_px: RMS distance of the corners to the lines through the vanishing point.
        n_lines: number of lines used.
        nfev: function evaluations of the refinement.
    """

    homogeneous: FloatArray
    rms_px: float
    n_lines: int
    nfev: int

    @property
    def at_infinity(self) -> bool:
        """True when the point is at infinity (the lines are parallel in the image)."""
        x, y, w = self.homogeneous
        return bool(abs(w) <= INFINITY_RATIO * np.hypot(x, y))

    @property
    def point_px(self) -> FloatArray:
        """(2,) pixel coordinates.

        Raises:
            DegenerateGeometryError: the point is at infinity (use ``homogeneous``).
        """
        if self.at_infinity:
            raise DegenerateGeometryError(
                "the vanishing point is at infinity (the image lines are parallel); use its "
                "homogeneous coordinates")
        return self.homogeneous[:2] / self.homogeneous[2]


def _conditioner(points: FloatArray) -> FloatArray:
    """(3, 3) similarity taking pixels to zero mean and unit RMS radius."""
    m = points.mean(axis=0)
    s = float(np.sqrt(np.mean(np.sum((points - m) ** 2, axis=1))))
    if not s > 0:
        raise DegenerateGeometryError("all corners coincide; no lines to intersect")
    return np.array([[1 / s, 0.0, -m[0] / s], [0.0, 1 / s, -m[1] / s], [0.0, 0.0, 1.0]])


def _canonical(v: FloatArray) -> FloatArray:
    v = v / np.linalg.norm(v)
    if v[2] < 0 or (v[2] == 0 and (v[0] < 0 or (v[0] == 0 and v[1] < 0))):
        v = -v
    return v


def vanishing_point(lines_points: Sequence[FloatArray], *, refine: bool = True,
                    max_nfev: int = 100) -> VanishingPoint:
    """Optimal vanishing point of a family of lines, each given by its corners (METHODS.md 6.3).

    Minimizes sum_i sum_k dist(p_ik, line through v and centroid_i)^2 over v on the unit
    sphere of a conditioned image frame (zero mean, unit RMS radius), starting from the
    linear estimate (the smallest right singular vector of the stacked TLS lines).
    Solved by ``scipy.optimize.least_squares`` (Levenberg-Marquardt, adaptive damping)
    on a 2-vector in the tangent plane of the start, with the analytic Jacobian.

    Args:
        lines_points: L >= 2 arrays (N_i >= 2, 2) of pixels, one per line of the family.
        refine: run the nonlinear refinement (else the linear estimate).
        max_nfev: evaluation budget of the refinement.

    Returns:
        The vanishing point (finite or at infinity).

    Raises:
        NotEnoughPointsError: fewer than 2 lines.
        DegenerateGeometryError: all lines coincide.
    """
    seqs = [np.asarray(p, float).reshape(-1, 2) for p in lines_points]
    if len(seqs) < 2:
        raise NotEnoughPointsError(f"a vanishing point needs at least 2 lines, got {len(seqs)}")
    allp = np.concatenate(seqs)
    T = _conditioner(allp)
    cond = [p @ T[:2, :2].T + T[:2, 2] for p in seqs]
    fitted = [fit_line(p) for p in cond]
    Lmat = np.array([f.line for f in fitted])
    _, sv, Vt = np.linalg.svd(Lmat)
    if sv[1] < 1e-12 * sv[0]:
        raise DegenerateGeometryError("all lines of the family coincide; no vanishing point")
    v0 = Vt[-1]
    m_h = np.column_stack([[f.centroid for f in fitted], np.ones(len(fitted))])
    idx = np.concatenate([np.full(len(p), i) for i, p in enumerate(cond)])
    P_h = np.column_stack([np.concatenate(cond), np.ones(len(idx))])
    B = np.linalg.svd(v0[None, :])[2][1:].T  # (3, 2) orthonormal basis of the tangent plane
    # Gradient of p . (m x v) with respect to v is p x m (constant per point).
    g_num = np.cross(P_h, m_h[idx])

    def sphere(delta: FloatArray) -> tuple[FloatArray, float, FloatArray]:
        w = v0 + B @ delta
        nw = float(np.linalg.norm(w))
        return w / nw, nw, w

    def residuals(delta: FloatArray) -> FloatArray:
        v, _, _ = sphere(delta)
        lines = np.cross(m_h, v)[idx]
        return np.einsum("ij,ij->i", P_h, lines) / np.hypot(lines[:, 0], lines[:, 1])

    def jacobian(delta: FloatArray) -> FloatArray:
        # Hand-written: d/dv of (p . l) / |l_ab| with l = m x v, chained with v = w / |w|.
        v, nw, _ = sphere(delta)
        lines = np.cross(m_h, v)[idx]
        den = np.hypot(lines[:, 0], lines[:, 1])
        num = np.einsum("ij,ij->i", P_h, lines)
        lab = lines.copy()
        lab[:, 2] = 0.0
        g_den = np.cross(lab, m_h[idx]) / den[:, None]
        dd_dv = g_num / den[:, None] - (num / den**2)[:, None] * g_den
        dv_dw = (np.eye(3) - np.outer(v, v)) / nw
        return dd_dv @ dv_dw @ B

    nfev = 0
    delta = np.zeros(2)
    if refine:
        try:
            sol = least_squares(residuals, delta, jac=jacobian, method="lm", xtol=1e-14,
                                ftol=1e-14, gtol=1e-14, max_nfev=max_nfev)
        except (ValueError, np.linalg.LinAlgError) as err:
            raise SolverError(f"vanishing-point refinement failed: {err}") from err
        if np.isfinite(sol.x).all() and np.sum(sol.fun**2) <= np.sum(residuals(delta) ** 2):
            delta = sol.x
        nfev = int(sol.nfev)
    v_c = sphere(delta)[0]
    scale = 1.0 / T[0, 0]
    rms = float(np.sqrt(np.mean(residuals(delta) ** 2)) * scale)
    v = _canonical(np.asarray(np.linalg.solve(T, v_c), dtype=np.float64))
    return VanishingPoint(v, rms, len(seqs), nfev)


@dataclass(frozen=True, slots=True, eq=False)
class BoardVanishing:
    """The four vanishing points of one chessboard image."""

    rows: VanishingPoint
    columns: VanishingPoint
    diagonals: VanishingPoint
    antidiagonals: VanishingPoint


def board_vanishing_points(grid: FloatArray, *, min_points: int = 3) -> BoardVanishing:
    """Vanishing points of the rows, columns, diagonals and anti-diagonals of a grid.

    Raises:
        NotEnoughPointsError: the grid is too small for two lines in some family
            (e.g. fewer than 3 x 3 corners for the diagonals).
    """
    fam = grid_families(grid, min_points=min_points)
    out = {}
    for name in FAMILIES:
        lines = fam.family(name)
        if len(lines) < 2:
            raise NotEnoughPointsError(
                f"the {grid.shape[0]} x {grid.shape[1]} grid has {len(lines)} {name} of "
                f">= {min_points} corners; a vanishing point needs 2: use a larger board")
        out[name] = vanishing_point(lines)
    return BoardVanishing(**out)


# --------------------------------------------------------------- Caprile & Torre


def orthocenter(v1: FloatArray, v2: FloatArray, v3: FloatArray) -> FloatArray:
    """(2,) orthocenter of the triangle of three finite vanishing points (px).

    For three mutually orthogonal directions it is the principal point (METHODS.md 5.3).
    """
    a, b, c = (np.asarray(v, float) for v in (v1, v2, v3))
    A = np.array([b - c, a - c])
    rhs = np.array([(b - c) @ a, (a - c) @ b])
    if abs(np.linalg.det(A)) < 1e-12 * np.linalg.norm(A) ** 2:
        raise DegenerateGeometryError("the three vanishing points are collinear; "
                                      "their directions are not mutually orthogonal")
    return np.linalg.solve(A, rhs)


def focal_from_orthogonal_pair(v1: FloatArray, v2: FloatArray,
                               principal_point: FloatArray) -> float:
    """Focal f = sqrt(-(v1 - c) . (v2 - c)) for vanishing points of orthogonal directions (px)."""
    c = np.asarray(principal_point, float)
    f2 = -float((np.asarray(v1, float) - c) @ (np.asarray(v2, float) - c))
    if not f2 > 0:
        raise DegenerateGeometryError(
            f"(v1 - c) . (v2 - c) = {-f2:g} is not negative: the two directions are not "
            "orthogonal for this principal point")
    return float(np.sqrt(f2))


@dataclass(frozen=True, slots=True, eq=False)
class VanishingResult:
    """Intrinsics from vanishing points (square pixels, zero skew).

    Attributes:
        f_px: focal length (px).
        principal_point: (2,) (u0, v0) in pixels.
        image_size: (width, height).
        per_image: the four vanishing points of each board image.
        n_constraints: number of orthogonality equations used.
        fixed_principal_point: True when (u0, v0) was held at the image centre.
        rms_constraint: RMS of the orthogonality residuals in the conditioned frame.
    """

    f_px: float
    principal_point: FloatArray
    image_size: tuple[int, int]
    per_image: tuple[BoardVanishing, ...]
    n_constraints: int
    fixed_principal_point: bool
    rms_constraint: float

    @property
    def u0(self) -> float:
        """Principal point u0, px."""
        return float(self.principal_point[0])

    @property
    def v0(self) -> float:
        """Principal point v0, px."""
        return float(self.principal_point[1])

    @property
    def K(self) -> FloatArray:
        """(3, 3) camera matrix: focal f_px (no skew, unit aspect), principal point."""
        return np.array([[self.f_px, 0.0, self.u0], [0.0, self.f_px, self.v0], [0, 0, 1.0]])

    @property
    def camera(self) -> CameraModel:
        """The distortion-free camera of these intrinsics."""
        return CameraModel(self.image_size, self.K)


def intrinsics_from_vanishing(grids: Sequence[FloatArray], image_size: tuple[int, int], *,
                              fix_principal_point: bool | None = None,
                              min_points: int = 3) -> VanishingResult:
    """Caprile & Torre intrinsics from chessboard corner grids (METHODS.md 5, 6.4).

    Each image gives two constraints (v_i - c w_i) . (v_j - c w_j) + f^2 w_i w_j = 0
    (rows vs columns, diagonals vs anti-diagonals; homogeneous v = (x, y, w), so points
    at infinity count too). Expanded they are linear in (c, W = f^2 + |c|^2):

        -(x_i w_j + x_j w_i) c_x - (y_i w_j + y_j w_i) c_y + w_i w_j W = -(x_i x_j + y_i y_j)

    solved by least squares in a frame centred on the image and scaled by max(w, h) / 2.

    Args:
        grids: (rows, cols, 2) corner grids, one per board image.
        image_size: (width, height).
        fix_principal_point: hold (u0, v0) at the image centre ((w - 1)/2, (h - 1)/2) and
            estimate f only; default: only for a single image (2 equations).
        min_points: shortest line used.

    Raises:
        NotEnoughViewsError: no grids, or too few equations.
        DegenerateGeometryError: the boards do not determine f (e.g. all fronto-parallel).
    """
    if not grids:
        raise NotEnoughViewsError("no corner grids given; need at least one board image")
    w, h = (int(x) for x in image_size)
    if fix_principal_point is None:
        fix_principal_point = len(grids) == 1
    s = max(w, h) / 2.0
    centre = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    N = np.array([[1 / s, 0.0, -centre[0] / s], [0.0, 1 / s, -centre[1] / s], [0, 0, 1.0]])
    boards = tuple(board_vanishing_points(np.asarray(g), min_points=min_points) for g in grids)
    rows, rhs = [], []
    for b in boards:
        for vi, vj in ((b.rows, b.columns), (b.diagonals, b.antidiagonals)):
            xi, yi, wi = _canonical(N @ vi.homogeneous)
            xj, yj, wj = _canonical(N @ vj.homogeneous)
            rows.append([-(xi * wj + xj * wi), -(yi * wj + yj * wi), wi * wj])
            rhs.append(-(xi * xj + yi * yj))
    A = np.array(rows)
    y = np.array(rhs)
    if fix_principal_point:
        a = A[:, 2]
        if not np.abs(a).max() > 1e-9:
            raise DegenerateGeometryError(
                "all vanishing points are at infinity (fronto-parallel boards): tilt the board")
        W = float(a @ y / (a @ a))
        c = np.zeros(2)
        resid = a * W - y
    else:
        if len(A) < 3:
            raise NotEnoughViewsError(f"{len(A)} equations cannot determine f, u0, v0; "
                                      "use two or more board images")
        x, _, rank, sv = np.linalg.lstsq(A, y, rcond=None)
        if rank < 3 or sv[-1] < 1e-8 * sv[0]:
            raise DegenerateGeometryError(
                "the board images do not determine the principal point (too similar "
                "orientations): tilt the board in different directions")
        c, W = x[:2], float(x[2])
        resid = A @ x - y
    f2 = W - float(c @ c)
    if not f2 > 0:
        raise DegenerateGeometryError(
            f"the orthogonality constraints give f^2 = {f2 * s * s:.4g} px^2 <= 0: the board "
            "views are too close to fronto-parallel or the corners are wrong")
    pp = centre + s * c
    return VanishingResult(f_px=float(s * np.sqrt(f2)), principal_point=pp, image_size=(w, h),
                           per_image=boards, n_constraints=len(A),
                           fixed_principal_point=bool(fix_principal_point),
                           rms_constraint=float(np.sqrt(np.mean(resid**2))))


# ----------------------------------------------------------------------- extrinsics


def _signed_direction(Kinv: FloatArray, v: FloatArray, p_start: FloatArray,
                      p_end: FloatArray) -> FloatArray:
    """Unit direction K^-1 v with the sign pointing from the corner p_start to p_end.

    With rays x0, x1 of the two corners and X1 - X0 = mu d, crossing with x0 gives
    lambda1 (x1 x x0) = mu (d x x0); lambda1 > 0 (in front), so sign(mu) is that of
    (x1 x x0) . (d x x0).
    """
    d = Kinv @ v
    d /= np.linalg.norm(d)
    x0 = Kinv @ np.append(p_start, 1.0)
    x1 = Kinv @ np.append(p_end, 1.0)
    if np.cross(x1, x0) @ np.cross(d, x0) < 0:
        d = -d
    return d


def pose_from_vanishing(K: FloatArray, grid: FloatArray, square: float, *,
                        vanishing: BoardVanishing | None = None
                        ) -> tuple[FloatArray, FloatArray]:
    """Board pose from its vanishing points and the known square size (METHODS.md 5, 6.4).

    r1 = K^-1 v_rows and r2 = K^-1 v_columns (normalized, signs along increasing column
    and row index), R = the rotation nearest [r1 r2 r1 x r2]; then t by the linear solve
    [x_k]_x (R B_k + t) = 0 over all corners (rays x_k = K^-1 [p_k; 1], board points
    B_k = (j square, i square, 0)), which fixes the scale by the square size.

    Args:
        K: (3, 3) camera matrix (distortion ignored: pass undistorted corners).
        grid: (rows, cols, 2) corners (px).
        square: square size (m).
        vanishing: precomputed vanishing points of this grid.

    Returns:
        (R_cam_board (3, 3), t_cam_board (3,)), x_cam = R x_board + t.
    """
    g = check_grid(grid)
    if not (np.isfinite(square) and square > 0):
        raise InputError(f"square size must be a positive length, got {square}")
    vp = vanishing if vanishing is not None else board_vanishing_points(g)
    Kinv = np.asarray(np.linalg.inv(K), dtype=np.float64)
    R_, C_ = g.shape[:2]
    r1 = _signed_direction(Kinv, vp.rows.homogeneous, g[R_ // 2, 0], g[R_ // 2, -1])
    r2 = _signed_direction(Kinv, vp.columns.homogeneous, g[0, C_ // 2], g[-1, C_ // 2])
    R = orthonormalize(np.column_stack([r1, r2, np.cross(r1, r2)]))
    jj, ii = np.meshgrid(np.arange(C_), np.arange(R_))
    B = np.column_stack([jj.ravel() * square, ii.ravel() * square, np.zeros(R_ * C_)])
    x = np.column_stack([g.reshape(-1, 2), np.ones(R_ * C_)]) @ Kinv.T
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    X = np.zeros((len(x), 3, 3))  # skew matrices [x]_x
    X[:, 0, 1], X[:, 0, 2] = -x[:, 2], x[:, 1]
    X[:, 1, 0], X[:, 1, 2] = x[:, 2], -x[:, 0]
    X[:, 2, 0], X[:, 2, 1] = -x[:, 1], x[:, 0]
    rhs = -np.einsum("nij,nj->ni", X, B @ R.T)
    t = np.linalg.lstsq(X.reshape(-1, 3), rhs.ravel(), rcond=None)[0]
    if t[2] < 0:
        raise DegenerateGeometryError("the board comes out behind the camera: the corner "
                                      "grid order does not match the board")
    return R, t


def stereo_from_poses(R_left: FloatArray, t_left: FloatArray, R_right: FloatArray,
                      t_right: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Rig transform from one board pose in each camera (METHODS.md 6.5).

    Returns:
        (R_B, T_B) = (R_r R_l^T, T_r - R_B T_l): x_right = R_B x_left + T_B.
    """
    R_B = np.asarray(R_right, float) @ np.asarray(R_left, float).T
    return R_B, np.asarray(t_right, float) - R_B @ np.asarray(t_left, float)


@dataclass(frozen=True, slots=True, eq=False)
class StereoRefinement:
    """Rig refined by reprojection and the adjacent-corner distance criterion.

    Attributes:
        R, T: refined rig (x_right = R x_left + T, T in the units of ``square``).
        R_initial, T_initial: the starting rig.
        rms_px: RMS reprojection error of the triangulated corners in both images.
        rms_distance: RMS of (triangulated adjacent-corner distance - square).
        nfev: function evaluations.
    """

    R: FloatArray
    T: FloatArray
    R_initial: FloatArray
    T_initial: FloatArray
    rms_px: float
    rms_distance: float
    nfev: int


def refine_stereo_adjacent(K_left: FloatArray, K_right: FloatArray,
                           grids_left: Sequence[FloatArray], grids_right: Sequence[FloatArray],
                           square: float, R0: FloatArray, T0: FloatArray, *,
                           distance_weight: float = 0.1, max_nfev: int = 200
                           ) -> StereoRefinement:
    """Refine a stereo rig from adjacent-corner distances (METHODS.md 6.5).

    Minimizes, over R_B and T_B, the reprojection error of the linearly triangulated
    corners in both images and the difference between the triangulated distance of
    adjacent corners and the true square size.

    The distance residuals are converted to pixels by f / Z (estimated as the mean
    image spacing of adjacent left corners divided by the square size) and multiplied by
    ``distance_weight``; they fix the scale of T_B. The default 0.1 reflects their noise:
    a triangulated distance carries the depth noise of two points (about 1 mm, i.e.
    1.3 px equivalent, for a 0.12 m baseline at 0.6 m and 0.2 px corner noise), several
    times the reprojection noise; at weight 1 they pull the rig off (measured on
    synthetic rigs: 5-8 mm baseline error instead of about 1 mm).

    Args:
        K_left: (3, 3) left camera matrix (corners undistorted).
        K_right: (3, 3) right camera matrix (corners undistorted).
        grids_left: per board pose, (rows, cols, 2) left corners.
        grids_right: the same board poses' (rows, cols, 2) right corners.
        square: square size (m).
        R0: (3, 3) initial rig rotation, x_right = R x_left + T.
        T0: (3,) initial rig translation (m).
        distance_weight: weight of the distance residuals (see above).
        max_nfev: evaluation budget of the least-squares solver.

    Returns:
        The refined rig and its fit measures.

    Raises:
        InputError: grids of different numbers or shapes.
        SolverError: the least-squares solver failed.
    """
    if len(grids_left) != len(grids_right) or not grids_left:
        raise InputError(f"need the same number (>= 1) of left and right grids, got "
                         f"{len(grids_left)} and {len(grids_right)}")
    gl = [check_grid(g) for g in grids_left]
    gr = [check_grid(g) for g in grids_right]
    for a, b in zip(gl, gr, strict=True):
        if a.shape != b.shape:
            raise InputError(f"left and right grids differ in shape: {a.shape} vs {b.shape}")
    uv_l = [g.reshape(-1, 2) for g in gl]
    uv_r = [g.reshape(-1, 2) for g in gr]
    shapes = [g.shape[:2] for g in gl]
    P_l = np.hstack([K_left, np.zeros((3, 1))])

    def unpack(x: FloatArray) -> tuple[FloatArray, FloatArray]:
        return rotvec_to_matrix(x[:3]), x[3:]

    def parts(x: FloatArray) -> tuple[FloatArray, FloatArray]:
        R, T = unpack(x)
        P_r = K_right @ np.column_stack([R, T])
        reproj, dist = [], []
        for (nr, nc), a, b in zip(shapes, uv_l, uv_r, strict=True):
            X = triangulate_linear([P_l, P_r], [a, b], min_parallax_rad=0.0)
            for Kc, uv, Xc in ((K_left, a, X), (K_right, b, X @ R.T + T)):
                p = Xc @ np.asarray(Kc, float).T
                reproj.append((p[:, :2] / p[:, 2:3] - uv).ravel())
            G = X.reshape(nr, nc, 3)
            dist.append((np.linalg.norm(np.diff(G, axis=1), axis=2) - square).ravel())
            dist.append((np.linalg.norm(np.diff(G, axis=0), axis=2) - square).ravel())
        return np.concatenate(reproj), np.concatenate(dist)

    # Metres to pixels: f / Z ~ the mean image spacing of adjacent corners per square
    # (from the data, so the objective does not depend on the starting point).
    spacing = float(np.mean([np.linalg.norm(np.diff(g, axis=1), axis=2).mean() for g in gl]))
    to_px = distance_weight * spacing / square

    def residuals(x: FloatArray) -> FloatArray:
        r, d = parts(x)
        return np.concatenate([r, d * to_px])

    x0 = np.concatenate([matrix_to_rotvec(np.asarray(R0, float)), np.asarray(T0, float)])
    try:
        sol = least_squares(residuals, x0, method="trf", jac="3-point", xtol=1e-12,
                            ftol=1e-12, gtol=1e-12, max_nfev=max_nfev)
    except (ValueError, np.linalg.LinAlgError, DegenerateGeometryError) as err:
        raise SolverError(f"stereo refinement failed: {err}") from err
    R, T = unpack(sol.x)
    r, d = parts(sol.x)
    return StereoRefinement(R=R, T=T.copy(), R_initial=np.asarray(R0, float),
                            T_initial=np.asarray(T0, float),
                            rms_px=float(np.sqrt(np.mean(r.reshape(-1, 2) ** 2) * 2)),
                            rms_distance=float(np.sqrt(np.mean(d**2))), nfev=int(sol.nfev))


__all__ = [
    "FAMILIES",
    "BoardVanishing",
    "FittedLine",
    "GridFamilies",
    "StereoRefinement",
    "VanishingPoint",
    "VanishingResult",
    "board_vanishing_points",
    "check_grid",
    "fit_line",
    "focal_from_orthogonal_pair",
    "grid_families",
    "intrinsics_from_vanishing",
    "line_distances_px",
    "orthocenter",
    "pose_from_vanishing",
    "refine_stereo_adjacent",
    "stereo_from_poses",
    "vanishing_point",
]
