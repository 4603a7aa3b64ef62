# Motion planning (area: robot motion; loaded by cell.motion.trajectory). SI units: m, rad, s.
#
# Joint position and velocity limits come from robot.yaml (URDF / FANUC manual B-83494EN/03).
# FANUC publishes no acceleration or jerk limits for the LR Mate 200iD, so these are chosen:
#   max_acceleration = 2.5 * v_max   (full speed after ~0.5 s including the jerk ramps)
#   max_jerk         = 10 * max_acceleration  (acceleration ramps of 0.1 s = 12.5 cycles at 8 ms)
# They are the hard limits check_trajectory enforces. Keep them at or below the Stream Motion
# limit table the controller reports (J519 packet type 3, per axis, vel/acc/jerk); the driver
# checks the wire side against that table separately.
speed_override: 0.5       # 0..1, time scaling: v x s, a x s^2, jerk x s^3 (same path, 1/s duration)
home_joints: [0.0, 0.0, 0.0, 0.0, -1.5707963267948966, 0.0]  # flange z pointing down [rad]
max_acceleration: [19.6, 16.6, 22.7, 24.0, 23.8, 43.6]    # [rad/s^2] J1..J6
max_jerk: [196.0, 166.0, 227.0, 240.0, 238.0, 436.0]      # [rad/s^3]
check_tolerance: 1.0e-6   # relative slack of check_trajectory on each limit (rounding only)
cartesian:                # straight-line TCP segments at speed_override = 1
  max_speed: 0.25               # [m/s]
  max_acceleration: 1.0         # [m/s^2]
  max_jerk: 10.0                # [m/s^3]
  max_angular_speed: 1.5        # [rad/s]
  max_angular_acceleration: 6.0 # [rad/s^2]
  max_angular_jerk: 60.0        # [rad/s^3]
  retries: 6                    # slow-downs tried when the joints would exceed their limits
  slowdown_margin: 0.9          # target fraction of the binding joint limit after a slow-down
  # A segment slowed below this fraction of its Cartesian speed (a wrist crossing near q5 = 0)
  # is also planned as three pieces on the same line, only the middle one slowed: where the
  # joints outran their velocity limit at full speed, split_pad of the segment either side.
  # The shorter plan wins (session 15: a 10 cm lift crossing the wrist took 23.9 s slowed whole).
  split_below: 0.5
  split_pad: 0.05
  split_depth: 2                # the pieces split again, at most this deep
grasp:
  pregrasp_distance: 0.10       # back-off along -approach (TCP -z) before the straight approach [m]
  lift_distance: 0.10           # straight lift along base +z after closing [m]
  post_rotation_angle: 1.5707963267948966  # paper sec. 4.2: turn the object 90 deg w.r.t. ground
  # rotation axis = horizontal projection of the TCP x or y axis, sense +/-; all candidates are
  # planned and the fastest feasible one is used (one sense can drive the wrist through q5 = 0)
  post_rotation_candidates: ["+y", "-y", "+x", "-x"]
  gripper_close_dwell: 0.5      # robot at rest while the gripper closes [s]
  gripper_open_at_start: true   # GripperEvent "open" at sample 0
  return_to: start              # start | place
  place_joints: null            # [rad] x6, required when return_to = place
  release_at_place: false       # GripperEvent "open" at the last sample (return_to = place)
