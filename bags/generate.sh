#!/usr/bin/env bash
# Regenerates the committed sample bags (rosbag2 folders: metadata.yaml + .mcap (zstd) + truth.yaml).
# Deterministic: the same command gives identical pixels. Run from anywhere:
#   bags/generate.sh            (uses the repository's .venv when present)
# Sizes: image noise is incompressible, so the committed bags use a low noise (sigma 0.5 grey
# levels) and 36 / 26 / 8 / 8 / 30 / 10 frames to stay under 25 MB in total; render longer or noisier bags with
# `calib-ros synth calibration` (defaults: 40 frames, noise 1.5, blur 0.6).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
py="${PYTHON:-$here/../.venv/bin/python}"
[ -x "$py" ] || py=python3
# --rate 1: the samples are stills (one board pose per second, as captured by hand); smooth
# 30 Hz streams, where the selector's motion test matters, come from `synth --frames 600`.
synth() { "$py" -m calib_ros synth calibration --force --no-progress --noise 0.5 --blur 0.6 --rate 1 "$@"; }

synth --out "$here/stereo_chessboard" --board chessboard --sequence good --frames 36 --seed 1
synth --out "$here/stereo_charuco" --board charuco --sequence good --frames 26 --seed 2
synth --out "$here/fronto_chessboard" --board chessboard --sequence fronto --frames 8 --seed 3
synth --out "$here/corner_chessboard" --board chessboard --sequence corner --frames 8 --seed 4
"$py" -m calib_ros synth tracking --out "$here/tracking_aruco" --frames 30 --noise 0.5 --seed 7 \
    --force --no-progress
# a 150 degree fisheye (equidistant) stereo pair; calibrate with --model equidistant
synth --out "$here/fisheye_chessboard" --board chessboard --sequence good --frames 10 --seed 7 \
    --lens equidistant --fov 150
du -sh "$here"/stereo_chessboard "$here"/stereo_charuco "$here"/fronto_chessboard \
    "$here"/corner_chessboard "$here"/tracking_aruco "$here"/fisheye_chessboard
