# Perception (cell/perception, drivers/hands; docs/perception.md). Metres, seconds.
localisation:
  z_min_m: 0.20
  z_max_m: 1.50
  pixel_stride: 2            # deproject every 2nd pixel in u and v (object ~1-4k points at 0.6 m)
  plane:                     # support-plane removal
    max_points: 6000         # RANSAC on an even subsample of this many points
    distance_m: 0.004        # RANSAC inlier band (D435 noise is ~1 mm at 0.6 m)
    iterations: 300
    keep_above_m: 0.005      # points within this of the table are table
  cluster:                   # DBSCAN on the points above the plane
    voxel_m: 0.004
    eps_m: 0.010
    min_points: 8
    min_cluster_points: 40
    max_extent_ratio: 1.40   # cluster diagonal <= 1.40 x model diagonal ...
    min_extent_ratio: 0.30   # ... and >= 0.30 x (a partial view, or a lying part)
    max_candidates: 3
  global_registration:       # FPFH + RANSAC, cluster -> model; sizes scale with the object
    voxel_per_diameter: 0.035  # voxel = 3.5 % of the model diagonal ...
    voxel_min_m: 0.004         # ... clipped to 4-10 mm
    voxel_max_m: 0.010
    normal_radius_voxels: 2.5
    fpfh_radius_voxels: 5.0
    fpfh_max_nn: 60
    max_correspondence_voxels: 2.5
    ransac_n: 3
    mutual_filter: false
    iterations: 10000
    confidence: 0.999
    edge_length_ratio: 0.8     # 0.9 rejected the right triplets on flat T-LESS faces (5 -> 2 failures of 45)
    attempts: 3                # re-seeded RANSAC runs while no fit passes the early acceptance
    flip_hypotheses: true      # also try ICP from the 6 flipped twins of the pose
    quarter_turns: true        # ... and, when neither that pose nor a flip scores early_fitness x early_agreement, its 12 quarter
                               # turns (+-90 deg about the same axes): the best refined beside the flip winner, the better fine fit
                               # kept, a kept turn not ending the attempts early (session 21: T-LESS 08/11/12 registered 90 deg off)
    seed: 0
  icp:                       # point-to-plane on the model's exact normals
    coarse_voxel_m: 0.003
    coarse_distance_m: 0.010
    coarse_iterations: 30
    flip_iterations: 8       # short ICP that scores each flipped twin
    fine_voxel_m: 0.0015
    fine_distance_m: 0.003
    fine_iterations: 40
    fine_max_points: 5000    # random subset of the scene cluster beyond this
  accept:                    # below these: LocalisationFailed, never a silent wrong pose
    min_fitness: 0.93
    max_rmse_m: 0.0020
    min_points: 100
    min_agreement: 0.90      # render-and-compare: share of expected-visible model points confirmed
    early_fitness: 0.985     # a fit this good ends the search at once; below it the remaining
    early_agreement: 0.975   # RANSAC attempts run and the best fit is kept
    agreement_tolerance_m: 0.006
    agreement_bin_px: 8      # self-occlusion z-buffer bins
    agreement_points: 1500   # model points checked
  axis_turns:                # a part revolute about an axis except for a feature (a mug's handle): after ICP,
    enabled: true            # re-fit from the pose turned by each of turns_deg, keep the best fitness x agreement
    turns_deg: [10, 20, 30, 40, 50, 60, 70, 80, 90, 100, 110, 120, 130, 140, 150, 160, 170, 180, 190, 200, 210, 220, 230, 240, 250, 260, 270, 280, 290, 300, 310, 320, 330, 340, 350]
    fit_turns_deg: [90, 180, 270]  # the axis is fitted (direction + point) with these turns
    inlier_m: 0.002          # a turned model point this near the surface is on the revolute body
    min_share: 0.60          # searched when >= 60 % of the model is revolute about the axis (mug 0.87) ...
    max_share: 0.97          # ... and < 97 % within 3 x inlier_m (a can: 1.00, not searched; mug 0.955)
    samples: 400             # model points of the axis fit (once per part, then cached on disk)
    fit_iterations: 120      # simplex steps per start of the axis fit
    refine_starts: 6         # all 6 starts: the mug's body axis is not the nearest by the unrefined cost
    min_gain: 0.01           # a turn replaces the fit only when fitness x agreement gains this
    search_below_fitness: 0.99    # an accepted fit with fitness >= this ... (pick seed 7: right >= 0.997, wrong turns 0.97-0.99 or low agreement)
    search_below_agreement: 0.95  # ... and depth agreement >= this is kept as it is (seed 7: right >= 0.969, wrong turns <= 0.921)
    search_min_fitness: 0.80      # a fit below this is off the body, not searched (seed 7: turned on the body 0.90-0.94, off 0.29-0.72)
    refine_best: 3           # turns re-fitted by ICP: the best by fitness x agreement at the unmoved turned pose (2: a near tie of the screen on a built-in mug frame, test_perception_axis_turns, kept a turn 53 deg off)
    screen_distance_m: 0.006 # ... that fitness: the share of the fit's scene points within this of the turned model
    screen_points: 400       # ... on this many scene points and agreement check points (even subsamples)
    cache_dir: ../.cache/revolute  # the axis fit, one file per model ("" disables the cache)
  flip_search:               # a fit the part localiser rejects, on the part's body: retried from its 6 flipped twins (ModelTemplate.flips) by the fast path's ICP
    enabled: true            # ... the best that passes the fast path's acceptance (fitness x agreement) replaces it
    min_fitness: 0.90        # ... only for a rejected fit with at least this fitness (pick seed 7: potted meat's confirmed near-twin 0.949, a flip of it 0.998; the other rejected fast fits there 0.29-0.85, each followed by an accepted fit)
hands:
  tracker:
    python: ../.venv-hands/bin/python   # made by tools/setup.sh: mediapipe==0.10.21 + numpy<2
    # The settings of the reference landmarks in ../shared/data/hands:
    static_image_mode: true
    max_num_hands: 2
    model_complexity: 1
    min_detection_confidence: 0.5
    min_tracking_confidence: 0.5
    start_timeout_s: 60.0
    request_timeout_s: 30.0
    image_is_mirrored: false         # the cell's D435 image is not mirrored: flip MediaPipe's label
  lift:
    window_half_px: 3                # 7x7 depth window
    min_valid_px: 5
    discontinuity_m: 0.015
    surface_to_joint_m: 0.008        # about a finger's radius
    palm_length_m: 0.090             # adult WRIST -> MIDDLE_MCP
    outlier_m: 0.015
    max_missing: 8                   # of 21
    mask_radius_m: 0.020             # finger radius + lifting error: points this near a bone are hand
    z_min_m: 0.20
    z_max_m: 1.50
  filter:
    window: 5
  grasp_moment:
    steady_frames: 5
    steady_motion_m: 0.004
    near_object_m: 0.025
clutter:                     # localisation among other objects (cell/perception/scene_match.py, docs/perception.md)
  features:
    pixel_stride: 2
    z_min_m: 0.20
    z_max_m: 1.60             # a cell's workspace; the room behind it only costs votes
    plane_max_points: 6000
    plane_distance_m: 0.006
    plane_iterations: 300
    plane_min_share: 0.25      # a plane with fewer of the points is not a table (then nothing is removed)
    plane_seed: 0              # session 17: our own seeded RANSAC (open3d's segment_plane drew per thread: not reproducible)
    keep_above_m: 0.006
    normal_radius_steps: 2.0   # scene normals over this many sampling steps
  candidates:                # point-pair-feature voting (cell/perception/ppf.py)
    step_diameters: 0.065      # model and scene sampled every 6.5 % of the part's diameter ...
    step_min_m: 0.006          # ... clipped to 6-12 mm (below 6 mm the sensor noise dominates the normals)
    step_max_m: 0.012
    distance_step_ratio: 1.0
    angle_bins: 30             # 6 deg
    alpha_bins: 30
    reference_stride: 5
    peaks_per_reference: 3
    min_scene_points: 30
    cluster_centre_diameters: 0.08
    cluster_angle_rad: 0.35
    max_hypotheses: 60
    region_diameters: 0.5      # at most region_hypotheses clusters with centres within 0.5 d of a region's first:
    region_hypotheses: 12      # a big neighbour's faces took all 60 slots before the real mustard's truth (rank 128)
    align_points: 100          # every vote aligned by projective point-to-plane ICP, radii in steps ([] = off;
    align_distances_steps: []  # [3, 2, 1] measured: more right on the tuning scenes, but wrong on the real frame)
    align_damping: 0.05
    cluster_align_steps: []    # session 18: the clusters kept for the rendered check aligned first (radii in steps; [] = off) ...
    cluster_align_keep_better: false  # ... an aligned cluster kept only where its quick check beats the voted one's
    seed: 0
    # session 17: a second candidate source, PPF voting within the scene's Euclidean segments
    # (ppf.vote_segments; docs/perception.md "Localisation in clutter", step 2b)
    segment_link_steps: 0.0        # off (session 17: +1-2 right ICP starts of 91, no answer gained, +11-25 % CPU); 1.5 measured: points closer than this x the step are one segment ...
    segment_concave_rad: 0.35      # ... unless their normals meet in a concave crease sharper than 20 deg (parts touching)
    segment_max_diameters: 1.25    # a segment at most this x d across (the part alone or the visible part of it, a few stray points) ...
    segment_min_points: 8          # ... holding at least this many points votes on its own:
    segment_references: 12         # up to 12 of its points (evenly spread) are references, paired within the segment only
    segment_hypotheses: 2          # its best 2 pose clusters (quick check) are verified beside the 60
    segment_starts: 2              # and the best verified candidates of (at most 2) segments get a coarse ICP pass beside the 12
    # session 21 (docs/perception.md step 2c): with segment_link_steps 1.5 and chroma 0.03 the tuning seeds gave 135 -> 137 right
    # < 50 %, 0 wrong, the report seeds 72 -> 73 of 93, 2 wrong either way, at x1.15-1.17 CPU (over the 0.5 s target): off
    segment_chroma_max: 0.0        # session 21: segments also cut where the chroma (RGB / sum, L1) changes by more than this (0 = off) ...
    segment_dark_value: 45         # ... or where one point is darker than this (max RGB: its chroma is noise) and the other is not
    segment_restrict_votes: false  # session 21: the whole scene's references pair only within their own segment (tuning: 135 -> 134, +5 / -6: off) ...
    segment_restrict_min_points: 20  # ... when it holds at least this many points (a smaller one pairs with all)
    quick_check_starts: 0          # session 19: the quick check's best clusters (its order) left out of the coarse cut get a coarse ICP pass beside the 12 (0 = off)
  verify:
    prescore_points: 200
    prescore_mode: soft        # 'ratio', 'share' or 'soft' (docs/perception.md: truth in the best 16 clusters 44 % -> 65 %)
    prescore_violation_weight: 2.0
    soft_sigma_m: 0.002        # soft fit weight exp(-e^2 / 2 sigma^2), sigma = 2 mm + 0.006 z^2 (5.8 mm at 0.8 m)
    soft_sigma_per_z2: 0.006
    prescore_depth_shift: 0.0  # session 11b: 2.0 (the soft fit about each vote's median depth error within 2 tau) measured, not kept (docs/perception.md)
    # session 20: the quick check counts only what the rendered check could see (docs/perception.md step 3c; 0 = off).
    # Measured on tuning seeds 1000-1019 at views 600, dark 45, grazing 1.25, floor 0.25, 4 px: same recall, 1 wrong of 60: off
    prescore_views: 0          # view directions of the check points' self-visibility table (ray-cast once per part)
    prescore_view_tol_m: 0.003 # self-hidden when the mesh lies more than this in front of the point (the points are voxel averages)
    prescore_dark_value: 0     # a check point without depth on a pixel darker than this (max RGB) is unknown, not missed
    prescore_grazing_rad: 0.0  # and so is one seen beyond this angle from its normal
    prescore_min_counted: 0.0  # the denominator is at least this share of the visible check points
    prescore_violation_px: 0   # a check point violates only when the camera sees past it at every pixel within this many px
    table_penetration_m: 0.006 # model points more than tau(z) = 6 mm + 0.010 z^2 below the support plane are inside
    table_penetration_per_z2: 0.010  # the table (it was 1 cm flat: the real cracker box at 1.03 m reaches 13.5 mm below the fitted plane)
    table_penetration_share: 0.02
    table_penetration_weight: 5.0
    max_rays: 800
    tau_m: 0.006
    tau_per_z2: 0.010          # tau(0.8 m) = 12.4 mm: the z^2 stereo noise plus a few mm bias
    ring_px: 4
    ring_weight: 0.5
    ring_needs_fit: true       # the outline ring counts only next to a fitting model pixel (an occluder in front is not continuation)
    min_model_pixels: 150
  appearance:                # session 12: the outline ring continuing in the part's colour (docs/perception.md)
    chroma_continue_max: 0.03  # a ring pixel within this chroma (L1 of RGB / sum) of the part's fitting pixels beside it continues in colour
  refine:
    coarse_top: 12             # session 10 (was 16): on the tuning seeds the first right candidate after the coarse pass was at rank <= 4
    refine_top: 3
    duplicate_centre_diameters: 0.10
    select_tau_m: 0.015
    distances_m: [0.015, 0.006, 0.003]
    twin_distances_m: [0.006, 0.003]  # each near-twin of the answer: the fine passes (one pass at 6 mm: no CPU saved on the report run, docs/perception.md)
    twin_screen_margin: 0.30   # a twin whose unrefined render (at the answer's ICP fitness) is this far below the answer is not refined
    iterations: 10
    voxel_m: 0.004
    min_points: 30
    fitness_tau_m: 0.002       # fitness at 2 mm + 0.008 z^2 (6.6 mm at 0.76 m: ~2 sigma of the z^2 noise)
    fitness_tau_per_z2: 0.008
  decision:
    min_score: 0.70
    min_visible_fraction: 0.15
    ambiguous_margin: 0.10
    distinct_diameters: 0.10
    instance_centre_diameters: 0.30  # --all: distinct instances; and a rival for `ambiguous` must lie within this of the best (session 10)
    min_confidence: 0.62       # session 17 (reproducible code, tuning seeds 1000-1023 replayed: 0.55 -> 71 / 3, 0.60 -> 69 / 0,
                               # 0.62 -> 68 / 0, 0.65 -> 67 / 0; the highest wrong at 0.591); 0.65 in sessions 15-16, 0.60 in 12-14
                               # (session 19: with outline_crease_deg 25 the tuning replay gave 0.62 -> 140 / 1, 0.65 -> 140 / 0 right < 50 % / wrong)
    max_unknown_share: 0.60    # session 10: answers over a depth hole (most of the render without depth) were wrong as often as right (tuning seeds 1000-1047)
    max_ring_unknown_share: 0.50  # session 11: ... refused only when the hole goes on past the outline (more of the ring without depth): a dark part's own hole ends there
    distant_rivals: true       # session 11: a pose at another place within the margin that fails only min_confidence makes the answer ambiguous
    refute_rays: 12800         # session 14: a same-place rival within the margin is rendered with the answer on one grid (0 = off) ...
    refute_violation_share: 0.40      # ... and is no rival when this share (and >= verify.min_model_pixels) of its pixels where the two differ violates free space
    refute_own_violation_share: 0.10  # while at most this share of the answer's does (docs/perception.md, "Session 14")
    # (1, fit ratio, visible, occluded, outline continuation, unknown, ICP fitness, outline continuing in colour):
    # the first seven fitted in session 9 by `cell bench perception --clutter --calibrate` on seeds 1000-1011
    # (refined candidates of every asked part plus a refinement from its true pose, and an absent part; the
    # unknown share held at 0: it lets a pose over a depth hole win); session 12: the bias and the colour term
    # fitted with those fixed (`--calibrate-colour`, the refined candidates of seeds 1000-1047)
    confidence_weights: [-12.709, 6.551, 0.764, -2.744, -12.920, 0.0, 7.432, -7.198]
    # session 15: each refined detection rendered again (<= answer_rays) and its confidence recalibrated on
    # (1, logit of the confidence above, median depth residual about its median in sigma(z), outline ring behind
    # the part (a depth edge), outline ring in front, tight fit within answer_tight_sigmas): fitted on the refined
    # detections of tuning seeds 1000-1047 (docs/perception.md, "Session 15"; 2-fold replay 124 -> 134 right, 0 wrong)
    answer_rays: 3200
    answer_tight_sigmas: 1.5
    answer_weights: [-1.028, 0.848, -2.130, 1.856, -1.611, 1.736]
    # session 19: at the answer the outline continuation (of the first-stage confidence under answer_weights) counts only
    # where the observed surface goes on without bending by outline_crease_deg or more from the normal of the part's fitting
    # pixels beside it (a neighbour flush with the part meets it at a crease; a pose pasted into a larger face does not).
    # Normals: the depth box-filtered over outline_crease_box_px, differenced over +- outline_crease_baseline_px. 0 = off.
    # Shipped off: tuning seeds 1000-1047 replayed at 25 deg / min_confidence 0.65: 135 -> 140 right < 50 %, 0 wrong; the report
    # seeds 0:20 run once: 77.4 -> 79.6 % but wrong 2 -> 4 of 80 (docs/perception.md, "Session 19 (clut2)")
    outline_crease_deg: 0.0
    outline_crease_box_px: 5
    outline_crease_baseline_px: 3
    # session 18, localise_exclusive (`cell bench perception --clutter --mode exclusive`): the parts in view each
    # localised alone, then an answer with more than this share of its explained pixels already explained by a more
    # confident answer of another part is refused (tuning seeds 1000-1047: the right answers share <= 6 %, the wrong
    # ones that a neighbour's answer explains 62 % and 99 %; docs/perception.md, "Session 18"). 1.0 = off
    claimed_share_max: 0.30
    # session 21, localise_with_catalogue (`cell bench perception --clutter --mode catalogue`): the part-mode answer refused
    # when another part of the cell's catalogue (clutter.yaml scene.objects in the bench), localised on the answer's explained
    # pixels only, explains more than claimed_share_max of them with a passing, more confident pose. Its search per other
    # part: this many PPF references on those pixels, this many pose clusters rendered, this many coarse ICP passes, 1 fine
    catalogue_references: 40
    catalogue_hypotheses: 20
    catalogue_coarse_top: 4
    twin_tolerance_m: 0.004    # near-symmetric twins (within ~the sensor sigma at 0.8 m) of each answer are checked
    equivalent_tolerance_m: 0.002      # twins within 2 mm mean distance whose 98 % of turned points land within 10 mm
    equivalent_max_deviation_m: 0.010  # of the surface are one answer, not ambiguity: the equivalents the plan stage
    equivalent_quantile: 0.98          # swaps the pose for (config/cell.yaml grasp.symmetric; a test keeps them equal)
    equivalent_refine_start_m: 0.005   # session 16: a scanned turn within 5 mm mean distance is refined by point-to-point ICP onto
    equivalent_refine_iterations: 20   # the model (20 steps) and then kept when it passes as above: the wood block's end-over-end
                                       # turn about an axis ~17 mm off its box centre (1.3-1.9 mm; the scanned ones 3.1 / 4.4 mm)
    equivalent_compose_rounds: 2       # session 21: the equivalents closed under composition (each product of two refined by ICP, kept when
                                       # it passes the same tests; foam brick 5 -> 8 and T-LESS 05 11 -> 13, both then closed; T-LESS 11 12 -> 17
                                       # and 08 14 -> 15 still open: products fail the tests); 0 = sessions 16-20
    equivalent_orbits: false           # session 21: a detection is no rival of the answer only when the two poses' equivalents reach the
                                       # same poses (for a set still open). Off: with the closure it acts only on T-LESS 11 / 08, whose right
                                       # answers it would refuse as ambiguous (main's list: T-LESS 05 of 1000, 1002, 1025); true = on
    add_points: 500
