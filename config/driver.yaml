# Robot driver (area: robot motion; loaded by drivers.robot.config.load_driver_config).
# Units: deg / deg/s / deg/s^2 / deg/s^3 on the FANUC side (wire), rad inside the cell.
backend: sim              # sim | stream_motion | rmi
cycle_s: 0.008            # THE control cycle [s]: 0.008 (125 Hz) or 0.004 (250 Hz); the loader passes it to
                          # motion planning (motion.dt), the sim cell (cell.yaml sim.dt) and the J519 simulator
j23_factor: 1.0           # FANUC J3 = URDF J3 - factor * J2 on the wire (stream, sim and RMI: RMI adds J2 to J3 on read)
start_tolerance_rad: 1.0e-3   # trajectory sample 0 vs current joints
standstill_tolerance_deg: 0.01  # "target reached" on the wire
standstill_cycles: 3      # consecutive not-in-motion statuses at the target
settle_timeout_s: 2.0     # after the last command, time allowed to report standstill
ready_timeout_s: 1.0      # wait for the controller's ready bit after Start
limit_rel_tol: 1.0e-3     # relative slack of the per-cycle vel/acc/jerk check (driver and sim)
plan_margin: 0.9          # planners (CLI) use this fraction of the controller limits

gripper:
  wr_io_type: 2           # J519 I/O type code used for digital outputs
  do_open: 1              # DO index set to open the gripper
  do_close: 2             # DO index set to close it (|do_open - do_close| < 16: one write)
  hold_cycles: 3          # idle open/close: cycles streamed at standstill carrying the write

stream_motion:
  host: 127.0.0.1
  port: 60015
  version: 1
  lost_cycles: 3          # no status for this many cycles -> controller_lost
  connect_timeout_s: 1.0
  limit_timeout_s: 0.2    # per limit request
  limit_retries: 3
  stop_before_start: true # clears a stale session (avoids MOTN-607 after a crash)
  limit_column: full_payload  # full_payload | no_payload: which limit table column is used
  axes: 6
  clock_scale: 1.0        # controller s per wall s: 1 for hardware; != 1 only towards a loopback
                          # J519 simulator run with the same j519_sim.clock_scale (soak runs)

sim:
  realtime: false         # true: in-process controller ticks on the wall clock
  lost_cycles: 3
  clock_scale: 1.0        # with realtime: controller s per wall s (e.g. 8: an 8 ms cycle takes 1 ms)

rmi:
  host: 127.0.0.1
  port: 16001
  timeout_s: 2.0
  group_mask: 1

# The J519 controller simulator (drivers.robot.j519_sim) and the in-process sim backend.
j519_sim:
  host: 127.0.0.1
  port: 60015
  late_cycles: 5          # MOTN-603 after this many consecutive cycles without a command
  seq_window: 10          # first command may answer any of the last N statuses ($PKT_STACK)
  first_position_tol_deg: 1.0   # MOTN-625 threshold
  spin_s: 0.0005          # timer: sleep until deadline - spin_s, then busy-wait
  alarm_repeat_cycles: 25 # re-send the alarm notice this often while faulted
  max_cartesian_speed: 2000
  full_payload_derate: 0.8  # full-payload column = derate * no-payload column
  # Per-axis limits (FANUC convention, J1..J6). vel from FANUC B-83494EN/03; acc/jerk are
  # simulator assumptions (no published values), chosen so the J2/J3 coupling leaves headroom.
  vel_deg_s: [450.0, 380.0, 520.0, 550.0, 545.0, 1000.0]
  acc_deg_s2: [2000.0, 1800.0, 2400.0, 2800.0, 2800.0, 4500.0]
  jerk_deg_s3: [20000.0, 18000.0, 24000.0, 28000.0, 28000.0, 45000.0]
  # Stroke limits (FANUC convention). J3 is the URDF range shifted by the J2 range because the
  # pendant range of J3 was not verified (config/robot.yaml holds the planner's URDF limits).
  lower_deg: [-170.0, -100.0, -215.0, -190.0, -125.0, -360.0]
  upper_deg: [170.0, 145.0, 305.0, 190.0, 125.0, 360.0]
  initial_deg: [0.0, 0.0, 0.0, 0.0, -90.0, 0.0]
  limit_rel_tol: 1.0e-3   # relative slack of the simulated controller's own vel/acc/jerk check (MOTN-721/722)
  clock_scale: 1.0        # UDP simulator: controller s per wall s (the driver's stream_motion.clock_scale must match)

rmi_sim:
  host: 127.0.0.1
  port: 16001
  data_port: 0            # port handed out by FRC_Connect (0: any free port)
  major_version: 5
  minor_version: 0
