# FANUC LR Mate 200iD kinematic model (area: robot motion; loaded by cell.motion.kinematics).
#
# Source: ../shared/data/robots/lrmate200id/lrmate200id.urdf (ROS-Industrial
# fanuc_lrmate200id_support v0.5.1, limits from FANUC manual B-83494EN/03, default ranges,
# no extended-range options). Values copied verbatim from the URDF; tests/test_kinematics.py
# parses the URDF independently and checks FK against this file.
#
# Units: m, rad, rad/s. Joint convention: URDF (joint_3 is NOT the pendant J3; FANUC J3 =
# URDF J3 - J2, applied only at the driver boundary, see cell/motion/fanuc_convention.py).
# Frames: `base` = URDF `base` = FANUC World, 0.330 m above `base_link`, at J2 height.
# `flange` (this project) = FANUC faceplate = URDF `tool0`: z axis out of the faceplate along the
# J6 axis (what gripper.yaml's tcp2flange assumes). The URDF's own `flange` link (= link_6) has x
# out of the faceplate; `flange` is it rotated by rpy (pi, -pi/2, 0) (URDF joint flange-tool0).
model: lrmate200id
# base frame expressed in base_link (fixed joint base_link-base)
base_in_base_link_xyz: [0.0, 0.0, 0.330]
# project flange (= URDF tool0) expressed in the URDF flange link (fixed joint flange-tool0)
flange_in_urdf_flange_rpy: [3.141592653589793, -1.5707963267948966, 0.0]
joints:
  - name: joint_1
    origin_xyz: [0.0, 0.0, 0.330]   # in base_link
    origin_rpy: [0.0, 0.0, 0.0]
    axis: [0.0, 0.0, 1.0]
    lower: -2.9670597283903604      # -170 deg
    upper: 2.9670597283903604       # +170 deg
    max_velocity: 7.853981633974483 # 450 deg/s
  - name: joint_2
    origin_xyz: [0.050, 0.0, 0.0]
    origin_rpy: [0.0, 0.0, 0.0]
    axis: [0.0, 1.0, 0.0]
    lower: -1.7453292519943295      # -100 deg
    upper: 2.530727415391778        # +145 deg
    max_velocity: 6.632251157578453 # 380 deg/s
  - name: joint_3
    origin_xyz: [0.0, 0.0, 0.330]
    origin_rpy: [0.0, 0.0, 0.0]
    axis: [0.0, -1.0, 0.0]
    lower: -1.2217304763960306      # -70 deg (URDF joint_3; not checked against the pendant range)
    upper: 3.5779249665883754       # +205 deg
    max_velocity: 9.075712110370514 # 520 deg/s
  - name: joint_4
    origin_xyz: [0.0, 0.0, 0.035]
    origin_rpy: [0.0, 0.0, 0.0]
    axis: [-1.0, 0.0, 0.0]
    lower: -3.3161255787892263      # -190 deg
    upper: 3.3161255787892263       # +190 deg
    max_velocity: 9.599310885968812 # 550 deg/s
  - name: joint_5
    origin_xyz: [0.335, 0.0, 0.0]
    origin_rpy: [0.0, 0.0, 0.0]
    axis: [0.0, -1.0, 0.0]
    lower: -2.181661564992912       # -125 deg
    upper: 2.181661564992912        # +125 deg
    max_velocity: 9.512044423369096 # 545 deg/s
  - name: joint_6
    origin_xyz: [0.080, 0.0, 0.0]
    origin_rpy: [0.0, 0.0, 0.0]
    axis: [-1.0, 0.0, 0.0]
    lower: -6.283185307179586       # -360 deg
    upper: 6.283185307179586        # +360 deg
    max_velocity: 17.453292519943297 # 1000 deg/s
