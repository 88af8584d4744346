"""Forces and moments on a tracked body by Newton-Euler, from its ``calib-ros track`` CSV.

    calib-ros track --bag BAG --calibration BAG --bodies BAG/bodies.yaml \\
        --point center_of_mass --gravity 0 1 0 --csv /tmp/poses
    python examples/newton_euler.py /tmp/poses/pendulum.csv --mass 0.5 --inertia 1e-3 2e-3 3e-3

For a rigid body of mass m and inertia I about its centre of mass (body axes), with the
CSV exported at the centre of mass (``--point center_of_mass``) and a gravity direction:

    F = m (a_c - |g| g_hat)                  resultant force on the body, world frame (N)
    M = I alpha_b + omega_b x (I omega_b)    resultant moment about the centre of mass,
                                             body frame (N m)

(Euler's equations). Rows without kinematics (ends of the bag, long occlusions) are skipped.
"""

from __future__ import annotations

import argparse
import csv
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

G = 9.80665  # standard gravity (m/s^2)


def newton_euler(csv_path: Path | str, mass: float, inertia_body: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(stamps_ns, F (N, 3) world frame in N, M (N, 3) body frame in N m) from the CSV."""
    with open(csv_path, newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["pax_mps2"] != "" and r["gx"] != ""]
    stamps = np.array([int(r["stamp_ns"]) for r in rows])

    def cols(*names: str) -> np.ndarray:
        return np.array([[float(r[n]) for n in names] for r in rows]).reshape(-1, len(names))

    a_c = cols("pax_mps2", "pay_mps2", "paz_mps2")  # centre of mass, world frame
    g_hat = cols("gx", "gy", "gz")
    w_b = cols("wbx_radps", "wby_radps", "wbz_radps")  # angular velocity, body frame
    al_b = cols("alphabx_radps2", "alphaby_radps2", "alphabz_radps2")
    I = np.asarray(inertia_body, float).reshape(3, 3)
    force = mass * (a_c - G * g_hat)
    moment = al_b @ I.T + np.cross(w_b, w_b @ I.T)
    return stamps, force, moment


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("csv", type=Path, help="one body's CSV from calib-ros track --csv")
    parser.add_argument("--mass", type=float, required=True, help="kg")
    parser.add_argument("--inertia", type=float, nargs=3, required=True,
                        metavar=("IXX", "IYY", "IZZ"),
                        help="principal moments about the centre of mass, body axes (kg m^2)")
    args = parser.parse_args(argv)
    stamps, force, moment = newton_euler(args.csv, args.mass, np.diag(args.inertia))
    print("stamp_ns,Fx_N,Fy_N,Fz_N,Mx_Nm,My_Nm,Mz_Nm")
    for s, f, m in zip(stamps, force, moment, strict=True):
        print(f"{s}," + ",".join(f"{v:.6g}" for v in (*f, *m)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
