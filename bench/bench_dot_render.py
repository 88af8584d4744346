"""The renderer's own error on dot centres, per sub-pixel sampling (synth.render).

A dot test scene measures the detector and the renderer together: the renderer estimates
each pixel's coverage of a disc from S x S samples, and the dot centroid (METHODS.md eq.
3e) inherits those errors. This bench renders one disc (white on black, facing the
camera, blur 0.6 px as the tracking scenes, no noise, no vignetting, no 8-bit rounding)
of 7 px and 14 px diameter (the 640x480 and 1280x720 scenes' dots) in a 64 x 64 pinhole
image, at 64 sub-pixel phases (an 8 x 8 grid), each phase at two whole-pixel places (as
a point's two images on a rig with horizontal rows share their phase in y, not their
pixels), and measures eq. 3e's centre against that of the same disc rendered with the
reference sampling: the mean of 32 multi-jittered 8 x 8 renders (each an unbiased
estimate of the exact pixel coverage; the reference's own error is printed). Per
sampling it prints, px per image axis:

- ``rms``: the renderer's error on the centre;
- ``shared (x, y)``: sqrt of the covariance of the errors at the two places of a phase
  (the part a point's two images share, which epipolar errors cannot see; 0 when the
  errors are independent between pixels);
- ``render``: CPU time (thread) of one frame of the 640x480 dot scene of
  ``bench_tracker.py`` (both images, rays cached; median of 3) beside the 3 x 3
  n-rooks default's in the same run.

Samplings: ``n-rooks S`` is the fixed pattern of every pixel (``RenderOptions(
supersample=S)``), ``jittered S`` a multi-jittered pattern per pixel (``jitter_seed=0``).

Run: ``OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_dot_render.py`` (about 10 min on a
busy machine). ``--test-scene 4 6 4j1`` instead tracks the 2-body dot scene of
``test/tracking/test_tracking_pipeline.py`` (seed 3, 64 frames) rendered with each sampling
(``S`` n-rooks, ``SjK`` multi-jittered with seed K; the tracker's default dot centres,
METHODS.md eq. 3f, ``--no-dot-disc-offset``: the plain centroids) and prints per body what
its ``test_dot_covariance_is_honest`` asserts (mean position NEES in (2, 4.5), >= 90 % of
the frames inside the 95 % ellipsoid); ``--frames N`` (default 64, the test's; with 16 or
fewer it lists the frames outside) and ``--seeds`` (default 3, the test's)
render the scene longer or with other noise, and beyond 16 frames it prints the range of
those figures over consecutive 16-, 32- and 64-frame blocks (the spread of a shorter
test's figure).
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np
from bench_tracker import CHI2_3_95

from calib_ros.core.camera import CameraModel
from calib_ros.core.targets import Face, Target
from calib_ros.synth.render import RenderOptions, render_radiance
from calib_ros.synth.tracking import DotPattern, tracking_scene
from calib_ros.tracking.markers import _dot_centres
from calib_ros.tracking.tracker import Tracker, TrackerOptions

SIZE = 64
F_PX = 800.0
DIAMETER_M = 0.014
SAMPLINGS = (("n-rooks", 3), ("n-rooks", 4), ("n-rooks", 6), ("n-rooks", 8),
             ("jittered", 3), ("jittered", 4), ("jittered", 6))
REFERENCE_RENDERS = 32


def _camera() -> CameraModel:
    """A distortion-free 64 x 64 pinhole camera."""
    c = 0.5 * (SIZE - 1)
    return CameraModel((SIZE, SIZE), [[F_PX, 0, c], [0, F_PX, c], [0, 0, 1]])


def _disc(uv: np.ndarray, diameter_px: float) -> Target:
    """A disc facing the camera whose centre projects to ``uv`` (px)."""
    z = F_PX * DIAMETER_M / diameter_px
    c = 0.5 * (SIZE - 1)
    X = np.array([(uv[0] - c) * z / F_PX, (uv[1] - c) * z / F_PX, z])
    n = X / np.linalg.norm(X)  # as TrackingScene.target orients a dot
    x = np.cross([0.0, 1.0, 0.0], n)
    x /= np.linalg.norm(x)
    R = np.column_stack([x, np.cross(n, x), n])
    face = Face(DotPattern(DIAMETER_M, "bright"), R, X, "dot")  # type: ignore[arg-type]  # Face.pattern: boards only
    return Target("dot", (face,))


def _image(cam: CameraModel, target: Target, options: RenderOptions) -> np.ndarray:
    """Blurred radiance x 255 (float): the render chain without noise and rounding."""
    L = render_radiance(cam, target, np.eye(3), np.zeros(3), options=options)
    return 255.0 * np.asarray(cv2.GaussianBlur(L, (0, 0), 0.6, borderType=cv2.BORDER_REFLECT),
                              np.float64)


def _centre(img: np.ndarray) -> np.ndarray:
    """Eq. 3e's centre of the one dot of a float image (detect_dots' steps, no rounding).

    detect_dots takes 8-bit images; its centroid (markers._dot_centres) is called here on
    the float image so that the rounding to grey levels does not mix into the renderer's
    error.
    """
    t = 0.5 * (np.median(img) + img.max())
    _, labels, stats, cents = cv2.connectedComponentsWithStats((img > t).astype(np.uint8),
                                                               connectivity=8)
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    extent = 0.5 * max(stats[k, cv2.CC_STAT_WIDTH], stats[k, cv2.CC_STAT_HEIGHT])
    return _dot_centres(img, labels, np.array([k]), cents[k:k + 1].astype(np.float64),
                        np.array([float(extent)]))[0]


def _places(rng: np.random.Generator) -> np.ndarray:
    """(64, 2, 2): per phase of an 8 x 8 grid, two image places of that phase (px)."""
    ph = (np.stack(np.meshgrid(np.arange(8), np.arange(8)), -1).reshape(-1, 2) + 0.5) / 8
    base = 0.5 * (SIZE - 1) - 0.5
    whole = rng.integers(-4, 5, size=(len(ph), 2, 2))
    return base + ph[:, None, :] + whole


def _render_ms(options: RenderOptions) -> float:
    """Median CPU ms of a 640x480 dot-scene frame (both images) with ``options``."""
    scene = tracking_scene(markers="dots", n_frames=4, n_bodies=4, options=options)
    scene.render_frame(0)  # the rays of this sampling, cached
    times = []
    for i in (1, 2, 3):
        t0 = time.thread_time()
        scene.render_frame(i)
        times.append(1e3 * (time.thread_time() - t0))
    return float(np.median(times))


def track_test_scene(sampling: str, disc_offset: bool, n_frames: int = 64,
                     seed: int = 3) -> None:
    """Track the test's 2-body dot scene rendered with ``sampling`` (``S`` or ``SjK``).

    With more than 16 frames it also prints, per body, the range of the mean NEES and of
    the share inside over consecutive blocks of 16, 32 and 64 frames (what a test of that
    many frames would see on each stretch of a longer scene: the spread of its figure;
    the first block is the test scene of that length).
    """
    S, _, jitter = sampling.partition("j")
    opts = RenderOptions(noise_sigma=1.5, blur_sigma_px=0.6, vignetting=0.12,
                         supersample=int(S), jitter_seed=int(jitter) if jitter else None)
    scene = tracking_scene(markers="dots", n_frames=n_frames, n_bodies=2, seed=seed,
                           options=opts)
    rig = scene.rig
    tracker = Tracker(rig.left, rig.right, rig.R, rig.T, scene.bodies,
                      options=TrackerOptions(dot_disc_offset=disc_offset))
    nees: list[list[float]] = [[] for _ in scene.bodies]
    for i in range(len(scene)):
        r = tracker.process(int(scene.left_stamps_ns[i]), *scene.render_frame(i))
        for k, b in enumerate(r.bodies):
            e = b.t_world_body - scene.state(i, k).position if b.tracked else np.full(3, np.inf)
            nees[k].append(float(e @ np.linalg.solve(b.covariance[:3, :3], e))
                           if b.tracked else np.inf)
    parts = []
    for k, v in enumerate(nees):
        a = np.array(v)
        part = f"body {k} NEES {a.mean():.2f}, inside {np.mean(a <= CHI2_3_95):.2f}"
        if n_frames > 16:
            for size in (16, 32, 64):
                if n_frames < 2 * size:
                    break
                blocks = a[:n_frames // size * size].reshape(-1, size)
                m, inside = blocks.mean(1), np.mean(blocks <= CHI2_3_95, axis=1)
                part += (f"; {len(blocks)} blocks of {size}: NEES {m.min():.2f}-{m.max():.2f} "
                         f"(first {m[0]:.2f}), inside {inside.min():.2f}-{inside.max():.2f} "
                         f"(first {inside[0]:.2f})")
        else:
            out = ", ".join(f"frame {i} {x:.1f}" for i, x in enumerate(a) if x > CHI2_3_95)
            part += f" (outside: {out})" if out else ""
        parts.append(part)
    print(f"test scene, {sampling}{' + eq. 3f' if disc_offset else ''}, seed {seed}, "
          f"{n_frames} frames:\n  " + "\n  ".join(parts), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--test-scene", nargs="+", default=[], metavar="SAMPLING")
    parser.add_argument("--dot-disc-offset", action=argparse.BooleanOptionalAction,
                        default=TrackerOptions().dot_disc_offset,
                        help="TrackerOptions.dot_disc_offset (METHODS.md eq. 3f; default: "
                             "the tracker's, on)")
    parser.add_argument("--frames", type=int, default=64, help="--test-scene's frames")
    parser.add_argument("--seeds", type=int, nargs="+", default=[3],
                        help="--test-scene's seeds (image noise)")
    args = parser.parse_args()
    if args.test_scene:
        for seed in args.seeds:
            for sampling in args.test_scene:
                track_test_scene(sampling, args.dot_disc_offset, args.frames, seed)
        return
    cam = _camera()
    places = _places(np.random.default_rng(7))
    base = RenderOptions(blur_sigma_px=0.6, background_texture=0.0)
    default_ms = None
    for diameter in (7.0, 14.0):
        ref = np.empty(places.shape)
        spread = []
        for p in range(len(places)):
            for a in range(2):
                target = _disc(places[p, a], diameter)
                imgs = [_image(cam, target, RenderOptions(
                    supersample=8, jitter_seed=s, blur_sigma_px=0.6, background_texture=0.0))
                    for s in range(REFERENCE_RENDERS)]
                ref[p, a] = _centre(np.mean(imgs, axis=0))
                if p < 8 and a == 0:  # the reference's own error: single renders' spread
                    single = np.array([_centre(img) for img in imgs[:8]])
                    spread.append(single - single.mean(0))
        ref_err = np.sqrt(np.mean(np.square(spread)) * 8 / 7 / REFERENCE_RENDERS)
        print(f"dot {diameter:g} px ({len(places)} phases x 2 places): reference "
              f"{REFERENCE_RENDERS} x jittered 8x8, its own error {ref_err:.4f} px rms")
        for kind, S in SAMPLINGS:
            opts = RenderOptions(supersample=S, jitter_seed=0 if kind == "jittered" else None,
                                 blur_sigma_px=base.blur_sigma_px,
                                 background_texture=base.background_texture)
            e = np.array([[_centre(_image(cam, _disc(places[p, a], diameter), opts))
                           for a in range(2)] for p in range(len(places))]) - ref
            A, B = e[:, 0], e[:, 1]
            cov = np.mean((A - A.mean(0)) * (B - B.mean(0)), axis=0)
            shared = np.sign(cov) * np.sqrt(np.abs(cov))
            line = (f"  {kind:8s} {S}x{S}: rms {np.sqrt(np.mean(e**2)):.4f} px, shared (x, y) "
                    f"{shared[0]:+.4f} {shared[1]:+.4f} px")
            if diameter == 7.0:
                scene_opts = RenderOptions(noise_sigma=1.5, blur_sigma_px=0.6, vignetting=0.12,
                                           supersample=S,
                                           jitter_seed=0 if kind == "jittered" else None)
                ms = _render_ms(scene_opts)
                if default_ms is None:
                    default_ms = _render_ms(RenderOptions(noise_sigma=1.5, blur_sigma_px=0.6,
                                                          vignetting=0.12))
                line += f"; render {ms:.0f} ms a 640x480 frame (3x3 n-rooks {default_ms:.0f})"
            print(line)


if __name__ == "__main__":
    main()
