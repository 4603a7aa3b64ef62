# The cell service and the list of its other config files (loaded by cell.configs.load_all).
# Keys are checked: an unknown key is an error. Units: m, rad, s.
# Relative paths in any config file resolve against the directory of the file that names them.
# Each fact has one key in one file; where a subsystem needs another file's fact, the loader
# (cell.configs.load_all) passes it in: the control cycle is driver.yaml's cycle_s.
cell_id: cell1                  # every key of the API lives under cell/<cell_id>/
files:                          # the other files of this cell's configuration (cell.configs.load_all)
  gripper: gripper.yaml
  planner: planner.yaml
  robot: robot.yaml
  motion: motion.yaml
  collision: collision.yaml
  driver: driver.yaml           # robot driver: backend (stream_motion | rmi | sim), host/port, the control cycle
  camera: camera.yaml           # camera backend, its settings, camera2base (sim: its `sim` section, camera to table frame)
  perception: perception.yaml
  physics: physics.yaml
  pendant: pendant.yaml
  clutter: clutter.yaml
  splits: splits.yaml
workspace:                      # the table and the part on it, for the sim and the hardware cell alike
  table_z: -0.33                # table top in the robot base frame [m] (base = J2 height, 0.330 above base_link)
  part_pose: [0.42, 0.0, 0.0]   # nominal part placement: x, y [m] (base frame), yaw [rad]; the sim feeder's, and where ICP starts
bus:
  mode: peer                    # peer: the service listens itself; client: connect to a zenohd router
  listen: tcp/127.0.0.1:7447    # `cell serve --listen ENDPOINT` overrides
  connect: []                   # routers to connect to (client mode), e.g. [tcp/zenohd:7447]
  multicast_scouting: false     # no multicast on a cell network: endpoints are configured
  shared_memory: false          # Zenoh's shared-memory transport: off. The API's messages are small JSON (<= jobs.max_payload_bytes) and its clients are mostly on other hosts; each session's 16 MB pool became resident page by page (~32 MB of a soak's memory growth)
  api_workers: 4                # query workers; stop/abort are answered on Zenoh's own callback thread, never queued behind them
  state_listen: ""              # a second endpoint answering only `state`, on Zenoh's lowlatency transport (peer mode; "" = none; e.g. tcp/127.0.0.1:7448; CellService(state_listen=) overrides). A client that asks there with lowlatency on too (CellClient state_connect=) saves the transport's queue hand-offs: bare get 0.31 -> 0.26 ms on loopback (docs/service.md "The state endpoint"). Not on the main endpoint: lowlatency cannot fragment, and a message over ~49 KB (camera/image, objects/*/model, a teach request up to jobs.max_payload_bytes) closed the link without an error
  state_max_reply_bytes: 32768  # the state endpoint's largest reply (the snapshot); a larger one is refused by name (state_too_large), never sent (measured limit of the lowlatency link: ~49 100 bytes of payload)
db: ../out/cell.db              # SQLite (WAL) for demos, jobs and events
pendant:
  port: 8080                    # reserved for the pendant web UI (later)
auth:
  enabled: false                # true: Zenoh user/password authentication + access control
  dictionary_file: ""           # user:password lines: accepted by the service session, and the keys of request proofs
  user: cell                    # the service's own principal when it connects to a router
  password_file: ""             # file holding that principal's password
  command_principals: [pendant, mes]   # may teach, submit/cancel jobs and send commands
  read_principals: [viewer]            # may only read state, health, demos, jobs, events
  pendant_principal: pendant    # the only user that may name an operator (-> pendant:<operator>) and send pendant/heartbeat
  request_max_age_s: 30.0       # signed request proofs further than this from the service clock are refused [s]
jobs:
  auto_start: true              # after an explicit `start` the cell keeps taking queued jobs (never after a boot, stop, abort or fault)
  max_queue: 100                # queued jobs beyond this are refused (queue_full)
  max_payload_bytes: 1048576    # larger query payloads are refused (payload_too_large)
  progress_min_interval_s: 0.1  # at most one progress message per job per interval (except stage changes)
  release_heap_after_job: true  # return the freed heap to the OS after a job (glibc malloc_trim; docs/service.md "Memory") ...
  release_heap_idle_s: 0.5      # ... once no job has started for this long [s]: back-to-back jobs keep their pages (a trim after each job made the next one fault them in again: ~7 k page faults a sim-cell job)
control:                        # one point of control (docs/safety.md)
  initial_mode: remote          # local (pendant) | remote (MES); a new database only, then the persisted mode
  initial_owner: anonymous      # in control on a new database ("" = nobody); anonymous = any client while auth is off, nobody with auth on
  pendant_timeout_s: 2.0        # local mode: no pendant heartbeat for this long while the arm moves -> stop (pendant_lost)
  monitor_period_s: 0.01        # monitor tick: settle stopping/aborting at rest, supervise workers, pendant watchdog
  call_timeout_s: 2.0           # an API call waiting longer than this for the state machine answers `busy`
  journal_batch: 256            # at most this many transitions/events/publications per SQLite transaction
store:                          # SQLite store of `db`
  busy_timeout_s: 2.0           # database locked longer than this = storage failure -> fault (storage_error)
  event_retention_rows: 200000  # the events table keeps at most this many rows ...
  event_retention_days: 90.0    # ... and none older than this [days]
  retention_check_every: 500    # prune after every this many events
sim:                            # the built-in simulated cell (cell run-sim, cell serve --sim)
  object: builtin_mug           # procedural part of cell/builtin.py on the table: builtin_mug | builtin_box
  seed: 0                       # part placements and camera noise
  part_jitter: [0.01, 0.01, 0.1]  # each new part lands within +-x, +-y [m], +-yaw [rad] of workspace.part_pose (uniform)
  time_scale: 1.0               # 1 = the sim controller runs in real time; <1 = as fast as the CPU allows (tests)
  robot: sim                    # execute-stage driver: sim (in-process J519 controller) | stream_motion (UDP J519 simulator)
  arm: physics                  # the arm behind the simulated controller: physics (MuJoCo cell: arm, gripper, part; docs/physics.md) | replay (the commanded joints are the arm's, no part physics: fast tests)
  drop: upright                 # physics: each new part falls onto the table from the feeder's orientation (upright) | from a random one (random) and comes to rest
  drop_tilt_deg: 5.0            # upright drops start tilted by up to this about a random horizontal axis [deg]
  lost_cycles: 25               # in-process sim controller shares the GIL: cycles without status before "lost" (hardware: driver.yaml)
hardware:                       # the hardware cell (cell serve without --sim)
  objects_dir: ../data/objects  # folder of part meshes (.ply/.obj/.stl, metres, standing on z = 0)
  objects: []                   # object ids (= mesh file stems) to load; empty = every mesh in the folder
  path_check: true              # arm-path check of every planned trajectory (arm links, gripper, held part vs table and cell obstacles) on a kinematic model of files.physics; refused by name (arm_path_collision) before any motion
localise:                       # re-localising the known part: ICP from the expected pose, global registration fallback
  enabled: true                 # false: always FPFH+RANSAC+ICP (config/perception.yaml)
  crop_margin_m: 0.02           # crop = bounding sphere of the part at the guess + this [m]
  keep_above_m: 0.005           # points within this of the (calibrated) table plane are table [m]
  centre_passes: 2              # centroid pre-alignments of the guess within the table plane
  voxel_m: 0.004                # scene voxel for the ICP [m]
  distances_m: [0.02, 0.008, 0.004]  # max correspondence distance per coarse-to-fine pass [m]
  iterations: 10                # ICP iterations per pass
  min_fitness: 0.97             # accept the fast path only above this share of crop points fitted ...
  max_rmse_m: 0.0018            # ... with an inlier RMSE below this [m] ...
  min_points: 150               # ... over at least this many crop points; else global registration
  alone_share: 0.90             # clutter fallback: a crop this much the part's own (within alone_distance_m) ...
  alone_distance_m: 0.006       # ... must pass the checks above, else pose_not_confirmed
  rescue_global: true           # a global pose its own check rejects is refined by the fast path (+ turn search) and taken if it passes the fast path's check
  fallback: global              # when the fast path fails: global (single-part FPFH+RANSAC+ICP) or clutter (issue 16, not yet safe: docs/perception.md)
grasp:
  require_force_closure: true   # a collision-free grasp without force closure fails the job
  approach_tilt:                # Method 3 (cell.grasp.variants): a demo whose approach, mapped to the part as it lies, is steep
    enabled: true
    threshold_deg: 30.0         # ... is turned about its closing axis until it is within this of straight down
    max_deg: 45.0               # ... by at most this (the pads stay on the demonstrated region)
    min_tilt_gain_deg: 5.0      # ... and only when that brings it at least this much nearer down (a near-vertical closing axis: a turn about it swings the approach sideways)
    level_threshold_deg: 20.0   # then a closing axis more than this above the table plane is turned toward it (one pad would go under the part: such grasps were refused or dropped, docs/physics.md session 10); null = off
    level_max_deg: 45.0         # ... by at most this, about the grasp point; then the tilt again about the levelled axis
    level_max_elevation_deg: 80.0  # ... but not an axis steeper than this: near vertical the levelling direction is undefined (the built-in mug's side pinch, axis ~88 deg up, turned the other way for a 0.02 deg change of the localised pose)
    face_align:                 # then the closing axis squared to the two faces it meets (docs/physics.md session 11: demos 20-30 deg off a box's faces slipped)
      enabled: true
      max_turn_deg: 45.0        # ... only for a turn up to this (larger: not the pinch the human showed; 30 until session 12: the sugar box's 31-45 deg pinches slipped unsquared, tune seed 7)
      min_turn_deg: 1.0         # ... and of at least this (smaller: the pads would not feel it)
      radius_m: 0.010           # the faces: part points within this of the closing axis's line through the grasp point (the pad's half width)
      facing_deg: 50.0          # ... whose normals face the pad (within this of the closing axis, each side its way; >= the largest turn, or a face 40-45 deg off is not seen; 60 took in the next face of a box, 50-60 deg off)
      cluster_deg: 15.0         # ... the face on each side: normals within this of their mean, re-taken twice (rounded edges, label creases)
      share_none: 0.55          # ... not squared when the smaller side's (weighted) share of facing normals in its face is this or less (tune seed: box sides 0.73-0.98; the mustard bottle's curved side 0.57, squared it lost its grip; until session 16 a hard count threshold 0.65)
      share_full: 0.75          # ... fully squared from this share up; between the two in proportion (a smoothstep), so a pose 0.1 deg away cannot flip the grasp (docs/physics.md session 17)
      min_face_samples: 3.0     # ... and fully only when each face weighs this many samples (planner object_sampling 2 mm spacing)
      soft_radius_m: 0.002      # a sample beyond radius_m fades from full weight to 0 over this band (one sample spacing of planner object_sampling: a sample entering the line's neighbourhood enters at weight 0)
      soft_deg: 6.0             # ... and one beyond facing_deg over this band; its membership of the face fades from cluster_deg over this band
      max_opposition_deg: 20.0  # ... whose mean normals are antiparallel within this, fading out over soft_deg beyond it (else no pair of faces: nothing to square to)
    mass_shift:                 # then the grasp point slid along the pads' width toward the part's centre of mass (docs/physics.md session 12: mustard pinches 35-50 mm off it turned out of the grip)
      enabled: true
      max_shift_m: 0.025        # ... by at most this
      min_offset_m: 0.020       # ... only when the grasp point is this far or more from it along the pad width (tune seed: nearer, the picks held; slid, some left the region)
      region_margin_m: 0.010    # ... the pad centre kept this far inside the demonstrated region's extent along the pad width (the pad's half width)
    upright:                    # when escape refuses the demo as mapped, or places it only by the region fallback: the same demo with its approach tilted near straight down and its closing axis levelled (docs/physics.md session 13: a potted-meat pinch 32 deg off down, axis 20 deg up, left a pad in the air at every placement)
      enabled: true
      down_within_deg: 5.0      # ... its tilt: the approach within this of straight down (capped by max_deg as the first candidate's)
      level_within_deg: 5.0     # ... its levelling: the closing axis within this of the table plane (capped by level_max_deg)
      min_change_deg: 2.0       # ... only when that changes the approach or the closing axis by at least this (else it is the same grasp)
  symmetric:                    # plan the demo on the symmetric equivalent of the localised pose whose approach is nearest down
    enabled: true
    tolerance_m: 0.002          # equivalents: turns mapping the surface onto itself within this mean distance (4 mm admits 60 deg turns of a 60x45x80 mm box; 2 mm: its 180 deg turns only)
    min_twin_gain_deg: 5.0      # ... and only when its mapped approach is this much nearer straight down (the search finds some turns twice, 1-2 deg apart)
    max_deviation_m: 0.010      # ... and only when 98 % of the model's points, turned, land within this of the model (the built-in mug's handle: 15-21 mm off, refused; box/can flips 2-5 mm, kept)
    deviation_quantile: 0.98
    reach_fallback: true        # the arm cannot reach the demo planned on the chosen equivalent (IK of the grasp, pre-grasp and lift poses): the nearest equivalent it reaches, as near straight down within min_twin_gain_deg (docs/physics.md session 17: a soup can localised turned 131 deg about its axis was unreachable)
    revolute_test_turns_deg: [25.0, 70.0, 115.0, 160.0]  # a part is fully revolute (a can) when these turns about one axis are equivalents too (angles no 2/3/4/6-fold scan lists)
    revolute_step_deg: 15.0     # ... then its turns about that axis, this far apart, are equivalents for the reach fallback (its turn cannot be seen, so the plan chooses it)
  internal_entry:               # an internal grasp (a demonstrated bore) gripped just past the whole pad, not at the region's centroid (docs/physics.md session 15: abc_obj_03's 57 mm pocket was gripped 29 mm in, the fingertips struck the wall under the 2 deg tilt error)
    enabled: true
    pad_margin_m: 0.002         # the pad centre pad.length / 2 + this below the region's mouth (when the centroid is deeper)
  final_lever:                  # the FINAL grasp (after the fit and the escape) judged by its pad midpoint's offset from the centre of mass along the pads' width (docs/physics.md session 21: mass_shift decides at the demonstrated point, the fit and escape then moved mustard pads 18-35 mm off it)
    enabled: true
    torsion_lever_m: 0.005      # gravity's torque m g d (d: the offset along the pads' width) over the pads' torsional friction 2 mu F r / safety_factor (mu: collision.yaml force_closure.mu 0.5, F: physics.yaml gripper.grip_force 40 N) is re-planned; r the friction's mean lever about the pad centre (a curved side's line contact across the 20 mm pad: L/4)
    safety_factor: 2.0          # ... the lift and rotate accelerations and soft-contact creep (a 0.5 kg part: d up to 20 mm, the min_offset_m of the slide before the fit)
    density_kg_m3: 1000.0       # ... m = this x the mesh volume (the convex hull's if not watertight): filled food containers ~ water; a hollow part's hull over-estimates it (re-planned more often, never less)
    shift_fractions: [1.0, 0.5]  # ... the slide to the centre of mass, then half of it (the region of a curved side can end before the full slide's pads; the pad centre kept approach_tilt.mass_shift.region_margin_m inside the region); the first re-plan placed on the region in force closure nearer the centre of mass is taken, else the grasp stands
  reach_yaws_deg: [0, 45, 90, 135, 180, 225, 270, 315]  # several instances in view: the most visible one a straight-down TCP over its top reaches (IK) at one of these yaws
