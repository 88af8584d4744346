# A 1280 x 720 stereo rig no sample bag uses (bench_offline.py --resolution 1280x720).
left:
  width: 1280
  height: 720
  K: [905.0, 0.0, 643.5, 0.0, 903.2, 357.1, 0.0, 0.0, 1.0]
  D: [-0.21, 0.071, 0.0004, -0.0005, 0.0]
right:
  width: 1280
  height: 720
  K: [899.4, 0.0, 636.2, 0.0, 898.7, 362.8, 0.0, 0.0, 1.0]
  D: [-0.205, 0.066, -0.0003, 0.0004, 0.0]
stereo:
  baseline: 0.09
