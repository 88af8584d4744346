"""Error of detected fiducial centres against the truth, by distance from the image centre.

Renders the 4-body ArUco tracking scene (``tracking_scene``) on a 640x480 rig, detects
the markers (``detect_fiducials``), and compares each marker centre with the projection of
the true 3-D centre: radial (outwards positive) and tangential error per ring of distance
from the principal point, for the image-diagonal centre (``FiducialDetections.centers``)
and the lens-model centre (``centers_for``), and on fisheye rigs the lens-model centre of
the corners refined in each marker's frame (``detect_fiducials(..., camera=)``, as the
tracker detects them; ``marker frame``). Rigs: ``pinhole`` (the default rig, scene at
1 m), ``fisheye:FOV`` (``fisheye_rig``, the scene placed as ``calib-ros synth tracking
--lens equidistant`` places it), ``pinhole-short:FOV`` (a distortion-free pinhole with the
fisheye's K, same placement: the lens without its distortion).

Run: ``.venv/bin/python bench/bench_fiducial_corners.py [--rigs pinhole fisheye:150
pinhole-short:150] [--clean]`` (``--clean``: no noise, blur or vignetting).
"""

from __future__ import annotations

import argparse

import numpy as np

from calib_ros.core.camera import CameraModel
from calib_ros.synth.render import RenderOptions
from calib_ros.synth.rig import StereoRig, default_rig, fisheye_rig
from calib_ros.synth.tracking import FISHEYE_DISTANCE_M, FISHEYE_SPREAD, tracking_scene
from calib_ros.tracking.markers import detect_fiducials

RINGS = ((0, 60), (60, 120), (120, 400))


def _rig(spec: str) -> tuple[StereoRig, float, float]:
    kind, _, fov = spec.partition(":")
    if kind == "pinhole":
        return default_rig(), 1.0, 1.0
    rig = fisheye_rig(float(fov))
    if kind == "pinhole-short":
        def flat(c: CameraModel) -> CameraModel:
            return CameraModel(c.image_size, c.K, np.zeros(5), "plumb_bob")
        rig = StereoRig(flat(rig.left), flat(rig.right), rig.R, rig.T)
    elif kind != "fisheye":
        raise SystemExit(f"unknown rig {spec!r}: pinhole, fisheye:FOV or pinhole-short:FOV")
    return rig, FISHEYE_DISTANCE_M, FISHEYE_SPREAD


def run(spec: str, n_frames: int, clean: bool) -> None:
    rig, distance, spread = _rig(spec)
    opts = (RenderOptions(noise_sigma=0.0, blur_sigma_px=0.0, vignetting=0.0) if clean
            else RenderOptions(noise_sigma=1.5, blur_sigma_px=0.6, vignetting=0.12))
    scene = tracking_scene(markers="aruco", n_frames=n_frames, n_bodies=4, rig=rig,
                           options=opts, distance_m=distance, spread=spread)
    errs: dict[str, list[np.ndarray]] = {"diagonals": [], "lens model": []}
    if rig.left.is_fisheye:
        errs["marker frame"] = []
    radial_dir, radius, size = [], [], []
    for i in range(n_frames):
        images = scene.render_frame(i)
        for cam, img, R, T in ((rig.left, images[0], np.eye(3), np.zeros(3)),
                               (rig.right, images[1], rig.R, rig.T)):
            det = detect_fiducials(img, scene.bodies[0].dictionary)
            c_diag, c_model = det.centers, det.centers_for(cam)
            framed = detect_fiducials(img, scene.bodies[0].dictionary, camera=cam)
            c_framed = {int(m): c for m, c in zip(framed.ids, framed.centers_for(cam),
                                                   strict=True)}
            for k, body in enumerate(scene.bodies):
                s = scene.state(i, k)
                for j, mid in enumerate(body.marker_ids):
                    hit = np.flatnonzero(det.ids == mid)
                    if not len(hit) or (cam.is_fisheye and int(mid) not in c_framed):
                        continue
                    uv = cam.project((R @ (s.R @ body.points[j] + s.position) + T)[None])[0]
                    errs["diagonals"].append(c_diag[hit[0]] - uv)
                    errs["lens model"].append(c_model[hit[0]] - uv)
                    if cam.is_fisheye:
                        errs["marker frame"].append(c_framed[int(mid)] - uv)
                    d = uv - (cam.cx, cam.cy)
                    radius.append(np.linalg.norm(d))
                    radial_dir.append(d / max(radius[-1], 1e-9))
                    q = det.corners[hit[0]]
                    size.append(np.mean(np.linalg.norm(q - np.roll(q, 1, axis=0), axis=1)))
    rd, rr = np.array(radial_dir), np.array(radius)
    print(f"{spec} ({'clean' if clean else 'noise 1.5, blur 0.6, vignetting 0.12'}): "
          f"{len(rr)} marker images, side median {np.median(size):.1f} px")
    for name, e in errs.items():
        E = np.array(e)
        radial = np.sum(E * rd, axis=1)
        tang = E[:, 1] * rd[:, 0] - E[:, 0] * rd[:, 1]
        rings = []
        for lo, hi in RINGS:
            m = (rr >= lo) & (rr < hi)
            if m.any():
                rings.append(f"{lo}-{hi} px (n {m.sum()}): radial mean {radial[m].mean():+.3f} "
                             f"RMS {np.sqrt(np.mean(radial[m] ** 2)):.3f}, tangential RMS "
                             f"{np.sqrt(np.mean(tang[m] ** 2)):.3f}")
        print(f"  {name:10s} " + "\n             ".join(rings))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rigs", nargs="+", default=["pinhole", "fisheye:150",
                                                      "pinhole-short:150"])
    parser.add_argument("--frames", type=int, default=8)
    parser.add_argument("--clean", action="store_true")
    args = parser.parse_args()
    for spec in args.rigs:
        run(spec, args.frames, args.clean)


if __name__ == "__main__":
    main()
