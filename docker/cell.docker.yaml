# cell.yaml for the container (docker/compose.yaml): same keys as config/cell.yaml.
# The cell service (area: service; loaded by cell.service.config.load_cell_config).
# Keys are checked: an unknown key is an error. Units: m, rad, s.
cell_id: cell1                  # every key of the API lives under cell/<cell_id>/
bus:
  mode: client                  # a client of the zenohd router (docker/compose.yaml)
  listen: tcp/127.0.0.1:7447    # `cell serve --listen ENDPOINT` overrides
  connect: [tcp/zenohd:7447]
  multicast_scouting: false     # no multicast on a cell network: endpoints are configured
db: /data/cell.db                # SQLite (WAL) for demos, jobs and events; relative to the cwd
pendant:
  port: 8080                    # reserved for the pendant web UI (later)
auth:
  enabled: true                 # true: Zenoh user/password authentication + access control
  dictionary_file: ""           # user:password lines accepted by the service session
  user: cell                    # the service's own principal when it connects to a router
  password_file: /run/secrets/cell_password  # the service's principal on the router
  command_principals: [pendant, mes]   # may teach, submit/cancel jobs and send commands
  read_principals: [viewer]            # may only read state, demos, jobs, events
jobs:
  auto_start: true              # idle + queued job -> the service issues `start` itself
  max_queue: 100                # queued jobs beyond this are refused (queue_full)
  max_payload_bytes: 1048576    # larger query payloads are refused (payload_too_large)
  progress_min_interval_s: 0.1  # at most one progress message per job per interval (except stage changes)
sim:
  object: sim_soup_can          # YCB-like object on the table: sim_soup_can | sim_sugar_box
  seed: 0                       # object pose and camera noise
  table_z: -0.33                # table top in the robot base frame [m] (base = J2 height, 0.330 above base_link)
  camera_height: 0.7            # sim camera above the table, looking down [m]
  camera_noise: 0.001           # depth noise, std [m]
  camera_points: 6000           # points in one simulated depth frame
  pose_x: [0.38, 0.46]          # object position range on the table [m]
  pose_y: [-0.08, 0.08]
  dt: 0.008                     # controller cycle [s] (J519 at 125 Hz)
  time_scale: 1.0               # 1 = stream in real time; <1 streams faster (tests)
  pregrasp_offset: 0.10         # approach distance before the grasp [m]
  lift_height: 0.10             # lift after closing [m]
  post_rotate_angle: 1.5708     # wrist rotation after the lift [rad]
  vel_scale: 0.5                # fraction of the joint speed limits used by the sim trajectory
  robot: sim                    # execute-stage robot backend: sim | stream_motion (J519 simulator)
