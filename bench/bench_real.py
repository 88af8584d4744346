"""Real captures: views used, out-of-sample accuracy of ours vs OpenCV's best recipe, halves.

Run: ``.venv/bin/python bench/bench_real.py [SET ...] [--folds 5] [--flags] [--charuco DIR]
[--fetch-help]``

Each SET is ``FOLDER:LEFT_GLOB:RIGHT_GLOB:COLSxROWS:SQUARE_M`` (a stereo chessboard set of
stills paired by sorted name); default the in-repo copy of the shared real set,
``test/data/real/stereo_usb_640x480/images:leftPic*.jpg:rightPic*.jpg:8x11:0.012``.
For each set, single process:

- ours: :func:`calib_ros.calibration.views.collect_from_images` (the CLI's folder path:
  thorough detection, no motion test for stills), :func:`calibrate_stereo` with the default
  options (gate off, so a refused set is still measured), and
  :func:`calib_ros.calibration.crossval.cross_validate_stereo`;
- OpenCV's best recipe (as ``bench/bench_calibration.py``): ``findChessboardCorners``
  (default flags) + ``cornerSubPix`` half-window (5, 5), ``calibrateCamera`` per camera, then
  ``stereoCalibrate`` with ``CALIB_USE_INTRINSIC_GUESS`` (all with ``CALIB_FIX_K3``);
- the judge, a third detector: ``findChessboardCornersSB`` with
  ``EXHAUSTIVE | ACCURACY | NORMALIZE_IMAGE`` on the image cropped around the board.

Both are cross-validated on the same views (those where ours used the pair and OpenCV and
the judge found both boards) with the same folds (view ``i`` in fold ``i mod k``), and
scored on the judge's corners of the held-out views with the same functions
(``held_out_reprojection``, ``held_out_epipolar``). Printed: views used (ours, OpenCV),
cross-validated epipolar and reprojection errors and ours/OpenCV ratios, baselines, and
the halves |z| table of ours (:func:`calib_ros.calibration.crossval.halves_check`).

``--flags``: which chessboard flag combinations find which image, and their time per image.
``--charuco DIR``: the 4-camera ChArUco MP4 set (cam_1 left, cam_0 right; frames decoded
with ``cv2.VideoCapture``, grey image inverted, written once as PNG under
``~/.cache/calib_ros_real/charuco_4cam``): ours through the CLI's image path vs
``cv2.aruco.CharucoDetector`` + OpenCV's recipe on the common corners, judged on
CharucoDetector's corners. For every set: the default command's exit code, OpenCV's stereo
RMS, and at the end the halves |z| pooled over all sets. ``--fetch-help``: how to get
OpenCV's own stereo samples. Not a test.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from bench_calibration import TUTORIAL_SUBPIX, solve_cv  # noqa: E402

from calib_ros.calibration import detection as det  # noqa: E402
from calib_ros.calibration.calibrate import (  # noqa: E402
    CalibrationOptions,
    QualityGate,
    calibrate_stereo,
)
from calib_ros.calibration.crossval import (  # noqa: E402
    cross_validate_stereo,
    fold_indices,
    halves_check,
    held_out_epipolar,
    held_out_reprojection,
)
from calib_ros.calibration.views import collect_from_images  # noqa: E402
from calib_ros.core.camera import CameraModel  # noqa: E402
from calib_ros.core.observations import Detection  # noqa: E402
from calib_ros.core.targets import ChessboardPattern, Target, chessboard  # noqa: E402

FloatArray = NDArray[np.float64]
Gray = NDArray[np.uint8]
Pair = tuple[Detection, Detection]

DEFAULT_SET = ("test/data/real/stereo_usb_640x480/images:leftPic*.jpg:rightPic*.jpg:"
               "8x11:0.012")
JUDGE_FLAGS = cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY | cv2.CALIB_CB_NORMALIZE_IMAGE


@dataclass(frozen=True, slots=True)
class StereoSet:
    """A stereo chessboard set of stills."""

    folder: Path
    left_glob: str
    right_glob: str
    target: Target

    @classmethod
    def parse(cls, spec: str) -> StereoSet:
        folder, lg, rg, size, square = spec.split(":")
        cols, rows = (int(v) for v in size.lower().split("x"))
        return cls(Path(folder), lg, rg, chessboard(cols, rows, float(square)))

    def paths(self) -> tuple[list[Path], list[Path]]:
        return sorted(self.folder.glob(self.left_glob)), sorted(self.folder.glob(self.right_glob))

    def board_args(self) -> list[str]:
        """The CLI's board arguments of this set."""
        pattern = self.target.faces[0].pattern
        assert isinstance(pattern, ChessboardPattern)
        return ["--board", "chessboard", "--cols", str(pattern.cols), "--rows",
                str(pattern.rows), "--square", str(pattern.square)]


def _labelled(gray: Gray, pattern: ChessboardPattern, corners: FloatArray) -> Detection:
    """OpenCV corners in the target's canonical id order (the same rule as ours)."""
    grid = det._canonical_grid(gray, corners.reshape(pattern.rows, pattern.cols, 2))
    h, w = gray.shape
    return Detection(grid.reshape(-1, 2), np.arange(pattern.cols * pattern.rows), (w, h))


def opencv_corners(gray: Gray, pattern: ChessboardPattern) -> Detection | None:
    """OpenCV's best recipe's detector: default-flag classic detection + cornerSubPix 5 x 5."""
    found, corners = cv2.findChessboardCorners(gray, (pattern.cols, pattern.rows))
    if not found or corners is None:
        return None
    corners = cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1), TUTORIAL_SUBPIX)
    return _labelled(gray, pattern, np.asarray(corners, float).reshape(-1, 2))


def judge_corners(gray: Gray, pattern: ChessboardPattern, near: Detection | None, *,
                  flags: int = JUDGE_FLAGS) -> Detection | None:
    """The third detector: SB with ``flags`` (default EXHAUSTIVE | ACCURACY | NORMALIZE_IMAGE).

    Run on the image cropped to the board's box (``near``'s corners grown by two square
    spacings) when a detection is given: the same search in a fraction of the time.
    """
    x0 = y0 = 0
    search = gray
    if near is not None:
        pad = 2.0 * det.corner_spacing_px(near.image_points)
        lo = np.floor(near.image_points.min(axis=0) - pad).astype(int)
        hi = np.ceil(near.image_points.max(axis=0) + pad).astype(int)
        x0, y0 = max(lo[0], 0), max(lo[1], 0)
        search = np.ascontiguousarray(gray[y0:min(hi[1], gray.shape[0]),
                                           x0:min(hi[0], gray.shape[1])])
    found, corners = cv2.findChessboardCornersSB(search, (pattern.cols, pattern.rows),
                                                 flags=flags)
    if not found or corners is None:
        return None
    pts = np.asarray(corners, float).reshape(-1, 2) + np.array([x0, y0], float)
    return _labelled(gray, pattern, pts)


@dataclass(frozen=True, slots=True, eq=False)
class CvFit:
    left: CameraModel
    right: CameraModel
    R: FloatArray
    T: FloatArray
    rms_px: float = float("nan")  # stereoCalibrate's RMS


def opencv_stereo(pairs: Sequence[Pair], target: Target, size: tuple[int, int]) -> CvFit:
    """OpenCV's best recipe's solve (``bench_calibration.solve_cv``: calibrateCamera x 2,
    then stereoCalibrate with CALIB_USE_INTRINSIC_GUESS, k3 fixed)."""
    sol = solve_cv(pairs, target, size)
    return CvFit(CameraModel(size, sol.K1, sol.D1), CameraModel(size, sol.K2, sol.D2),
                 np.asarray(sol.R, float), np.asarray(sol.T, float).ravel(), sol.rms_px)


def opencv_cross_validation(pairs: Sequence[Pair], judge: Sequence[Pair], target: Target,
                            size: tuple[int, int], folds: int) -> tuple[float, float]:
    """(epipolar px, reprojection px) of OpenCV's recipe, k-fold, scored on ``judge``."""
    epi, res = [], []
    n = len(pairs)
    for test in fold_indices(n, folds):
        train = np.setdiff1d(np.arange(n), test)
        fit = opencv_stereo([pairs[i] for i in train], target, size)
        held = [judge[i] for i in test]
        epi.append(held_out_epipolar(fit.left, fit.right, fit.R, fit.T, held))
        res += [held_out_reprojection(fit.left, [p[0] for p in held], target),
                held_out_reprojection(fit.right, [p[1] for p in held], target)]
    r = np.concatenate(res)
    return float(np.mean(np.concatenate(epi))), float(np.sqrt(np.mean(np.sum(r**2, axis=1))))


@dataclass(frozen=True, slots=True, eq=False)
class Comparison:
    """Everything one real stereo set gives (see the module docstring)."""

    pairs_opencv: int  # pairs where OpenCV's recipe finds both boards
    used_ours: int
    common: int  # views cross-validated (ours used, OpenCV and judge found both)
    lost: list[str]  # files of pairs OpenCV finds that ours does not use
    ours_epipolar_px: float
    ours_reprojection_px: float
    cv_epipolar_px: float
    cv_reprojection_px: float
    baseline_ours_m: float
    sigma_baseline_ours_m: float
    baseline_cv_m: float
    folds: int
    our_pairs: tuple[Pair, ...] = ()  # every pair ours used (for the halves check)
    cv_rms_px: float = float("nan")  # OpenCV's stereo RMS on all its pairs


def compare(stereo_set: StereoSet, *, folds: int = 5,
            options: CalibrationOptions | None = None,
            ours: dict[int, Pair] | None = None,
            judge_flags: int = JUDGE_FLAGS) -> Comparison:
    """Ours vs OpenCV's best recipe on one set, the same views and folds (module docstring).

    Args:
        ours: the pairs ours used, by file index (their ``stamp_ns``, e.g. from a session
            the CLI saved); default: :func:`collect_from_images` here.
        judge_flags: the judge's SB flags (:func:`judge_corners`).
    """
    options = options or CalibrationOptions(gate=QualityGate(enabled=False))
    target = stereo_set.target
    pattern = target.faces[0].pattern
    assert isinstance(pattern, ChessboardPattern)
    lp, rp = stereo_set.paths()
    if ours is None:
        views = collect_from_images(lp, rp, target)
        ours = {int(a.stamp_ns): (a, b) for a, b in views.pairs if b is not None}
    cv_pairs: dict[int, Pair] = {}
    judge: dict[int, Pair] = {}
    size = next(iter(ours.values()))[0].image_size
    for k, (a, b) in enumerate(zip(lp, rp, strict=True)):
        ga, gb = (cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in (a, b))
        ca, cb = opencv_corners(ga, pattern), opencv_corners(gb, pattern)
        if ca is None or cb is None:
            continue
        cv_pairs[k] = (ca, cb)
        ja = judge_corners(ga, pattern, ca, flags=judge_flags)
        jb = judge_corners(gb, pattern, cb, flags=judge_flags)
        if ja is not None and jb is not None:
            judge[k] = (ja, jb)
    return _compare_pairs([p.name for p in lp], ours, cv_pairs, judge, target, size, folds,
                          options=options)


def _compare_pairs(names: Sequence[str], ours: dict[int, Pair], cv_pairs: dict[int, Pair],
                   judge: dict[int, Pair], target: Target, size: tuple[int, int], folds: int,
                   *, options: CalibrationOptions | None = None) -> Comparison:
    """The comparison once ours, OpenCV's and the judge's pairs are known (by file index)."""
    options = options or CalibrationOptions(gate=QualityGate(enabled=False))
    lost = [names[k] for k in sorted(cv_pairs) if k not in ours]
    common = sorted(set(ours) & set(cv_pairs) & set(judge))
    our_pairs = [ours[k] for k in common]
    full = calibrate_stereo(our_pairs, target, options=options)
    cv = cross_validate_stereo(our_pairs, target, full, options=options, folds=folds,
                               judge=[judge[k] for k in common], halves=False)
    cv_epi, cv_rep = opencv_cross_validation([cv_pairs[k] for k in common],
                                             [judge[k] for k in common], target, size, folds)
    cv_full = opencv_stereo([cv_pairs[k] for k in sorted(cv_pairs)], target, size)
    return Comparison(len(cv_pairs), len(ours), len(common), lost,
                      float(cv.epipolar_px or np.nan), cv.reprojection_px, cv_epi, cv_rep,
                      full.baseline_m, full.sigma_baseline_m,
                      float(np.linalg.norm(cv_full.T)), folds,
                      tuple(ours[k] for k in sorted(ours)), cv_full.rms_px)


# ----------------------------------------------------------------------------- reports


FLAG_STEPS = {
    "classic AT|NI|FC": ("c", cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
                         | cv2.CALIB_CB_FAST_CHECK),
    "classic AT|NI": ("c", cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE),
    "classic 0": ("c", 0),
    "SB NI": ("s", cv2.CALIB_CB_NORMALIZE_IMAGE),
    "SB 0": ("s", 0),
    "SB EX|NI": ("s", cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_NORMALIZE_IMAGE),
    "SB ACC|NI": ("s", cv2.CALIB_CB_ACCURACY | cv2.CALIB_CB_NORMALIZE_IMAGE),
}


def print_flags(stereo_set: StereoSet) -> None:
    """Which flag combination finds which image (and ours), time per image."""
    pattern = stereo_set.target.faces[0].pattern
    assert isinstance(pattern, ChessboardPattern)
    size = (pattern.cols, pattern.rows)
    lp, rp = stereo_set.paths()
    paths = lp + rp
    imgs = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in paths]
    finders = {name: (lambda g, m=m, f=f: (cv2.findChessboardCorners(g, size, flags=f)
                                          if m == "c" else
                                          cv2.findChessboardCornersSB(g, size, flags=f))[0])
               for name, (m, f) in FLAG_STEPS.items()}
    for name, opts in (("ours (streams)", det.DetectorOptions()),
                       ("ours (stills, thorough)", det.DetectorOptions(thorough=True))):
        finders[name] = lambda g, o=opts: det.detect(g, stereo_set.target, options=o) is not None
    print(f"{'detector':24s} {'found':>7s} {'ms/img':>7s}  missed")
    for name, find in finders.items():
        t0 = time.perf_counter()
        missed = [p.name for p, g in zip(paths, imgs, strict=True) if not find(g)]
        ms = 1000 * (time.perf_counter() - t0) / len(imgs)
        print(f"{name:24s} {len(imgs) - len(missed):3d}/{len(imgs):<3d} {ms:7.1f}  "
              f"{' '.join(missed)}")
    # Each camera's images served as a stream, hints chained (detect_next): the thorough
    # retry runs once on the frame after one that had the board.
    for method in ("classic", "sb", "auto"):
        opts = det.DetectorOptions(method=method)
        t0 = time.perf_counter()
        missed = []
        for side in (lp, rp):
            hint = det.DetectionHint()
            for path in side:
                found, hint = det.detect_next(imgs[paths.index(path)], stereo_set.target, hint,
                                              options=opts)
                if found is None:
                    missed.append(path.name)
        ms = 1000 * (time.perf_counter() - t0) / len(imgs)
        name = f"stream {method} (chained)"
        print(f"{name:24s} {len(imgs) - len(missed):3d}/{len(imgs):<3d} {ms:7.1f}  "
              f"{' '.join(missed)}")


def print_comparison(name: str, c: Comparison, *,
                     judge: str = "SB EXHAUSTIVE|ACCURACY corners") -> None:
    print(f"\n== {name}")
    print(f"views used: ours {c.used_ours}, OpenCV {c.pairs_opencv} (pairs with both boards); "
          f"OpenCV's pairs ours does not use: {c.lost or 'none'}")
    print(f"{c.folds}-fold cross-validation on {c.common} common views, judged on {judge}:")
    print(f"  {'':14s} {'ours':>8s} {'OpenCV':>8s} {'ratio':>7s}")
    print(f"  {'epipolar px':14s} {c.ours_epipolar_px:8.4f} {c.cv_epipolar_px:8.4f} "
          f"{c.ours_epipolar_px / c.cv_epipolar_px:7.3f}")
    print(f"  {'reproj px':14s} {c.ours_reprojection_px:8.4f} {c.cv_reprojection_px:8.4f} "
          f"{c.ours_reprojection_px / c.cv_reprojection_px:7.3f}")
    print(f"baseline: ours {1000 * c.baseline_ours_m:.3f} ± {1000 * c.sigma_baseline_ours_m:.3f}"
          f" mm, OpenCV {1000 * c.baseline_cv_m:.3f} mm (ours / OpenCV - 1 = "
          f"{100 * (c.baseline_ours_m / c.baseline_cv_m - 1):+.2f} %, aim within 1 %)")
    print(f"OpenCV's stereo RMS on its {c.pairs_opencv} pairs: {c.cv_rms_px:.3f} px (the default "
          "command must exit 0 where it is < 0.3 px)")


def print_halves_pairs(pairs: Sequence[Pair], target: Target) -> list[float]:
    """The halves table of ours on ``pairs`` (even/odd views); returns the z values."""
    options = CalibrationOptions(gate=QualityGate(enabled=False))
    full = calibrate_stereo(list(pairs), target, options=options)
    h = halves_check(list(pairs), target, full, options=options)
    print(f"halves ({h.views[0]} + {h.views[1]} views, even/odd): "
          f"|z| <= 2 for {100 * h.fraction_within_2:.0f} %, max |z| {h.max_abs_z:.2f}")
    for k, z in h.z.items():
        a, b = h.values[k]
        print(f"  {k:10s} {a:12.5g} {b:12.5g}  z {z:+6.2f}")
    return [float(z) for z in h.z.values()]


def charuco_frames(path: Path, *, invert: bool = True) -> list[Gray]:
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        g = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
        frames.append(255 - g if invert else g)
    cap.release()
    return frames


CACHE = Path.home() / ".cache" / "calib_ros_real"
CHARUCO_CAMS = ("cam_1", "cam_0")  # (left, right): cam_0's centre is at +x of cam_1


def charuco_target() -> Target:
    """The set's board (charuco.toml): 4 x 5 squares (3 x 4 inner corners), DICT_4X4_1000,
    54 mm squares, markers 0.75 of the square."""
    from calib_ros.core.targets import charuco

    return charuco(3, 4, 0.054, marker=0.75 * 0.054, dictionary="DICT_4X4_1000")


def extract_charuco_frames(folder: Path, cache: Path = CACHE / "charuco_4cam") -> list[list[Path]]:
    """Decode cam_1 and cam_0 (``cv2.VideoCapture``), invert, write ``frame_NNN.png`` once.

    The videos are synchronised frame by frame (calibration/extrinsic/timestamps.csv: the
    same sync index is the same frame index in every camera), so frame k of one camera
    pairs with frame k of the other. Returns the (left, right) frame paths.
    """
    out = []
    for cam in CHARUCO_CAMS:
        d = cache / cam
        paths = sorted(d.glob("frame_*.png"))
        if not paths:
            d.mkdir(parents=True, exist_ok=True)
            for k, g in enumerate(charuco_frames(folder / "calibration" / "extrinsic"
                                                 / f"{cam}.mp4")):
                cv2.imwrite(str(d / f"frame_{k:03d}.png"), g)
            paths = sorted(d.glob("frame_*.png"))
        out.append(paths)
    return out


def opencv_charuco(gray: Gray, target: Target, min_corners: int = 6) -> Detection | None:
    """cv2.aruco.CharucoDetector on the (inverted) grey frame, at least ``min_corners``."""
    board = target.faces[0].pattern.cv_board  # type: ignore[union-attr]
    corners, ids, _, _ = cv2.aruco.CharucoDetector(board).detectBoard(gray)
    if ids is None or len(ids) < min_corners:
        return None
    h, w = gray.shape
    return Detection(np.asarray(corners, float).reshape(-1, 2), np.asarray(ids).ravel(),
                     (w, h))


def _common_ids(pair: Pair) -> Pair:
    """Both detections restricted to their common ids (OpenCV's stereoCalibrate needs them)."""
    a, b = pair
    _, ia, ib = np.intersect1d(a.point_ids, b.point_ids, return_indices=True)
    return (Detection(a.image_points[ia], a.point_ids[ia], a.image_size),
            Detection(b.image_points[ib], b.point_ids[ib], b.image_size))


def compare_charuco(folder: Path, *, folds: int = 5) -> tuple[Comparison, int, int, int]:
    """Ours (the CLI's image path on the extracted frames) vs OpenCV on cam_1 + cam_0.

    OpenCV: ``CharucoDetector`` corners, pairs with at least 6 common corners, the best
    recipe's solve (:func:`opencv_stereo`) on the common corners. Both cross-validated on
    the common views with the same folds, judged on OpenCV's corners (no third ChArUco
    detector: the judge favours OpenCV). Returns the comparison, the frames where
    CharucoDetector finds each camera's board, and the default command's exit code.
    """
    target = charuco_target()
    lp, rp = extract_charuco_frames(folder)
    views = collect_from_images(lp, rp, target)
    ours = {int(a.stamp_ns): (a, b) for a, b in views.pairs if b is not None}
    cv_pairs: dict[int, Pair] = {}
    found = [0, 0]
    for k, (a, b) in enumerate(zip(lp, rp, strict=True)):
        da, db = (opencv_charuco(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE), target)
                  for p in (a, b))
        found[0] += da is not None
        found[1] += db is not None
        if da is not None and db is not None:
            pair = _common_ids((da, db))
            if len(pair[0]) >= 6:
                cv_pairs[k] = pair
    size = next(iter(cv_pairs.values()))[0].image_size
    c = _compare_pairs([p.name for p in lp], ours, cv_pairs, cv_pairs, target, size, folds)
    board = ["--board", "charuco", "--cols", "3", "--rows", "4", "--square", "0.054",
             "--marker", "0.0405", "--dictionary", "DICT_4X4_1000"]
    code = _default_command_code(str(lp[0].parent / "frame_*.png"),
                                 str(rp[0].parent / "frame_*.png"), board)
    return c, found[0], found[1], code


def _default_command_code(left_glob: str, right_glob: str, board: Sequence[str]) -> str:
    """Exit code of the default ``calib-ros calibrate`` on the two globs' files, in words.

    A set whose left and right files are the other way round is refused (exit 2, remedy
    ``--swap``); then the code with ``--swap`` is given too.
    """
    import contextlib
    import io

    from calib_ros.cli.main import main as cli_main

    argv = ["calibrate", "--no-progress", "--left-images", left_glob,
            "--right-images", right_glob, *board, "--no-report",
            "--out", str(CACHE / "out"), "--json"]
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        code = int(cli_main(argv))
    if code == 2 and "look swapped" in err.getvalue():
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            swapped = int(cli_main([*argv, "--swap"]))
        return f"{code} (refused: left and right files swapped), with --swap {swapped}"
    return str(code)


def print_charuco(folder: Path, *, folds: int = 5) -> list[float]:
    """Our pipeline vs OpenCV on cam_1 (left) + cam_0 (right) of the ChArUco set.

    Returns our halves z values (for the pooled table).
    """
    c, found_l, found_r, code = compare_charuco(folder, folds=folds)
    print(f"\n== ChArUco {folder} (cam_1 left, cam_0 right; inverted print)")
    print(f"CharucoDetector finds the board in {found_l} (cam_1) and {found_r} (cam_0) of "
          "111 frames")
    print(f"default command exit code {code}")
    print_comparison("ChArUco", c, judge="CharucoDetector corners (OpenCV's own: favours it)")
    return print_halves_pairs(c.our_pairs, charuco_target())


FETCH_HELP = f"""OpenCV's real stereo samples (samples/data/left01..14.jpg, right01..14.jpg, 9 x 6
inner corners, square size unknown: 1.0 unit, baselines in units; BSD/Apache licence, do
not commit them) into {CACHE / "opencv_stereo"}:
  git clone --depth 1 --filter=blob:none --sparse https://github.com/opencv/opencv /tmp/opencv
  git -C /tmp/opencv sparse-checkout set samples/data
  mkdir -p {CACHE / "opencv_stereo"}
  cp /tmp/opencv/samples/data/left[0-9][0-9].jpg /tmp/opencv/samples/data/right[0-9][0-9].jpg \\
     {CACHE / "opencv_stereo"}/
(from a bare mirror: git --git-dir=MIRROR show HEAD:samples/data/left01.jpg > left01.jpg, ...)
then: .venv/bin/python bench/bench_real.py {DEFAULT_SET} \\
  '{CACHE / "opencv_stereo"}:left[0-9][0-9].jpg:right[0-9][0-9].jpg:9x6:1.0'"""


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("sets", nargs="*", default=[DEFAULT_SET],
                   help="FOLDER:LEFT_GLOB:RIGHT_GLOB:COLSxROWS:SQUARE_M")
    p.add_argument("--folds", type=int, default=5)
    p.add_argument("--flags", action="store_true", help="print the flag table")
    p.add_argument("--charuco", type=Path, help="the 4-camera ChArUco MP4 folder")
    p.add_argument("--fetch-help", action="store_true",
                   help="how to get OpenCV's own stereo samples (not committed)")
    args = p.parse_args()
    if args.fetch_help:
        print(FETCH_HELP)
        return 0
    pooled: list[float] = []
    for spec in args.sets:
        s = StereoSet.parse(spec)
        if args.flags:
            print_flags(s)
        c = compare(s, folds=args.folds)
        print_comparison(spec, c)
        code = _default_command_code(str(s.folder / s.left_glob), str(s.folder / s.right_glob),
                                     s.board_args())
        print(f"default command exit code {code}")
        pooled += print_halves_pairs(c.our_pairs, s.target)
    if args.charuco is not None:
        pooled += print_charuco(args.charuco, folds=args.folds)
    z = np.abs(np.array(pooled))
    print(f"\npooled halves over {len(args.sets) + (args.charuco is not None)} sets: "
          f"{len(z)} values, |z| <= 2 for {100 * np.mean(z <= 2):.1f} % (aim >= 85 %), "
          f"max |z| {z.max():.2f} (aim <= 3.5)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
