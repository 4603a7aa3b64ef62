# Camera (drivers/camera, docs/perception.md). Lengths in metres.
backend: files          # realsense | files | sim
# Extrinsic: camera optical frame (x right, y down, z forward) -> robot base (table top z = 0).
# Default: 0.57 m from the table origin, tilted 39° from vertical, looking at the origin.
camera2base:
  - [1.0,  0.0,       0.0,      0.0]
  - [0.0, -0.773957,  0.633238, -0.36]
  - [0.0, -0.633238, -0.773957,  0.44]
  - [0.0,  0.0,       0.0,      1.0]
realsense:
  serial: ""            # empty: first device
  playback: ""          # path of a recording (.bag / .db3) to play instead of the live device
  width: 1280           # depth and colour stream size [px]
  height: 720
  fps: 30               # stream rate [1/s]
  real_time: false      # playback: false delivers every recorded frame, however slow we read
  timeout_s: 5.0        # no frame within this -> camera_error (live) / end of recording [s]
  sync_tolerance_s: 0.010  # depth and colour stamps closer than this form one frame [s]
files:
  directory: ../../shared/data/depth/d435   # relative to this file, like every config path
  depth_pattern: "depth_*.npy"
  color_pattern: "color_*.png"
  intrinsics: intrinsics.json
  loop: false           # true: start over after the last frame
sim:
  # The D435 colour intrinsics of ../shared/data/depth/d435 (depth aligned to colour).
  intrinsics:
    width: 1280
    height: 720
    fx: 927.17
    fy: 927.37
    cx: 651.32
    cy: 349.62
    depth_scale: 1000.0   # 1 mm quantisation, the D435 default depth unit
  table_size_m: 1.2     # side of the rendered square table [m]
  noise:
    baseline_m: 0.050       # D435 stereo baseline
    depth_focal_px: 640.0   # depth imager focal length at 1280x720 (HFOV ~87°)
    subpixel_rms_px: 0.08   # Intel's typical subpixel RMS for a textured, well-lit scene
    edge_jump_m: 0.010      # a neighbour this much farther marks a depth edge
    edge_dropout_prob: 0.6  # share of edge pixels lost (stereo occlusion / invalidation band)
    random_dropout: 0.002   # share of other pixels lost at random
    min_z_m: 0.28           # D435 minimum depth at 1280x720
    max_z_m: 3.0            # farther depth is invalid (0) [m]
  seed: 0               # depth-noise RNG
