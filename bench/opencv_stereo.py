"""A plain OpenCV stereo calibration script, as most users write one (bench_folder.py's baseline).

Run: ``python bench/opencv_stereo.py LEFT_GLOB RIGHT_GLOB COLS ROWS SQUARE_M``

findChessboardCorners (default flags) + cornerSubPix (11, 11) on every image,
calibrateCamera per camera, stereoCalibrate (CALIB_USE_INTRINSIC_GUESS) on the pairs found
in both; prints one JSON line (K1, D1, K2, D2, R, T, RMS).
"""

import glob
import json
import sys

import cv2
import numpy as np


def main() -> int:
    lg, rg, cols, rows, square = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), \
        float(sys.argv[5])
    pattern = (cols, rows)
    obj = np.zeros((cols * rows, 3), np.float32)
    obj[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.001)
    objs, left, right, size = [], [], [], None
    for lp, rp in zip(sorted(glob.glob(lg)), sorted(glob.glob(rg)), strict=True):
        found = []
        for path in (lp, rp):
            gray = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
            size = gray.shape[::-1]
            ok, corners = cv2.findChessboardCorners(gray, pattern)
            found.append(cv2.cornerSubPix(gray, corners, (11, 11), (-1, -1), crit) if ok
                         else None)
        if found[0] is not None and found[1] is not None:
            objs.append(obj)
            left.append(found[0])
            right.append(found[1])
    _, K1, D1, _, _ = cv2.calibrateCamera(objs, left, size, None, None)
    _, K2, D2, _, _ = cv2.calibrateCamera(objs, right, size, None, None)
    rms, K1, D1, K2, D2, R, T, _, _ = cv2.stereoCalibrate(
        objs, left, right, K1, D1, K2, D2, size, flags=cv2.CALIB_USE_INTRINSIC_GUESS,
        criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-6))
    print(json.dumps({"K1": K1.ravel().tolist(), "D1": D1.ravel().tolist(),
                      "K2": K2.ravel().tolist(), "D2": D2.ravel().tolist(),
                      "R": R.ravel().tolist(), "T": T.ravel().tolist(), "rms_px": rms,
                      "pairs": len(objs)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
