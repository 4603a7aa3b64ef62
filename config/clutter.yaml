# Cluttered-scene generator (cell/perception/clutter.py) and its benchmark (cell bench perception --clutter).
# Metres, radians, seconds. Scenes are generated from a seed at run time, never stored.
scene:
  objects: [ycb/003_cracker_box, ycb/004_sugar_box, ycb/005_tomato_soup_can, ycb/006_mustard_bottle,
            ycb/008_pudding_box, ycb/009_gelatin_box, ycb/010_potted_meat_can, ycb/011_banana,
            ycb/019_pitcher_base, ycb/021_bleach_cleanser, ycb/025_mug, ycb/035_power_drill, ycb/036_wood_block,
            ycb/052_extra_large_clamp, ycb/061_foam_brick,
            tless/tless_obj_05, tless/tless_obj_06, tless/tless_obj_08, tless/tless_obj_09, tless/tless_obj_11,
            tless/tless_obj_12, tless/tless_obj_19,
            industrial/itodd_obj_08, industrial/itodd_obj_16, industrial/abc_obj_03, industrial/abc_obj_28]
  min_objects: 3
  max_objects: 8
  table_size_m: 1.2
  region_radius_m: [0.07, 0.15]   # objects dropped within this radius of the table origin (3 -> 8 objects)
  footprint_cell_m: 0.004         # footprints rasterised on this grid must not overlap (parts may touch)
  place_attempts: 200             # rejection-sampling tries per object
  candidates: 12                  # of the first this many free positions, the one nearest the centre wins
  positions_per_orientation: 10   # positions tried per sampled resting orientation
  stack_share: 0.25               # share of parts dropped on top of others (resting on the highest point below)
  max_face_down: 2                # rest on one of the 3 largest hull facets
camera:
  intrinsics:
    width: 640
    height: 480
    fx: 615.0                       # D435 colour stream at 640x480
    fy: 615.0
    cx: 320.0
    cy: 240.0
    depth_scale: 1000.0             # 1 mm units
  distance_m: [0.55, 0.85]        # camera centre to the table origin
  tilt_rad: [0.60, 1.20]          # optical axis from the table's downward normal (34-69 deg)
  look_jitter_m: 0.03             # the camera looks at a point this near the origin
sensor:
  noise:                          # drivers/camera/sim.py apply_depth_noise: stereo error ~ z^2, edge dropout
    baseline_m: 0.050
    depth_focal_px: 320.0         # depth imager focal at 640x480
    subpixel_rms_px: 0.10
    edge_jump_m: 0.010
    edge_dropout_prob: 0.6
    random_dropout: 0.003
    min_z_m: 0.20
    max_z_m: 3.0
  bias_m: 0.003                   # a constant depth bias per scene, uniform in [-bias, +bias]
  dark_value: 45                  # albedo (max RGB channel) below this is a dark surface ...
  dark_dropout: 0.7               # ... whose depth is missing with this probability
  grazing_rad: 1.30               # surfaces seen beyond 74.5 deg from their normal ...
  grazing_dropout: 0.8            # ... have missing depth with this probability
  dark_share: 0.15                # share of objects given a dark colour (meshes without colour)
bench:
  report_seeds: [0, 10]             # scenes [first, last) reported by `cell bench perception --clutter`
  tune_seeds: [1000, 1012]       # scenes the parameters were tuned and the confidence calibrated on (not reported)
  occlusion_bins: [0.0, 0.1, 0.3, 0.5, 0.7, 1.0]
  max_targets_per_scene: 8        # objects of each scene asked for (the most visible first)
  min_visible_fraction: 0.05      # objects less visible than this are not asked for
  add_threshold: 0.10             # BOP: correct when ADD(-S) < 0.1 x diameter
  mode: part                      # part: one by one (the service's case); scene: the asked parts of a scene together (each pixel explained
                                  # by one accepted pose, localise_scene; measured worse on the tuning seeds, docs/perception.md)
  sweep_min_confidences: [0.55, 0.60, 0.65, 0.70, 0.80]   # --diagnose: the decision replayed on the refined detections at
  sweep_max_unknown_shares: [1.0, 0.7, 0.6, 0.5]    # each pair (how config/perception.yaml's operating point was chosen)
