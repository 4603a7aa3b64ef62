# Parallel-jaw gripper (SMC-style, as in the paper §4). Lengths in metres.
# Gripper frame: origin midway between the two pad centres, z = approach (palm -> object),
# y = closing axis (finger 1 on +y), x = y × z.
name: smc_parallel
pad:
  width: 0.020          # along x (paper: finger width 2 cm)
  length: 0.020         # along z, the contact face at the fingertip
  samples_x: 5          # pad surface sampled as a samples_x × samples_z grid of points with normals
  samples_z: 5
stroke:
  d_min: 0.004          # smallest distance between the pad faces [m]
  d_max: 0.140          # largest distance between the pad faces [m] (wide-stroke model)
closing_axis: [0.0, 1.0, 0.0]
finger:
  length: 0.100         # palm face to fingertip along z (paper: finger length 10 cm)
  thickness: 0.010      # along y, behind the pad face
  width: 0.020          # along x
  # [m] the outer face (the internal-grip face: the pad of an internal grasp) is a cylinder of this
  # radius about the finger's centre line, its apex at the full thickness; null = flat (ID jaws
  # radiused to the bores they grip). Session 13: the flat faces' corners (31.2 mm across the
  # closed pair) cleared the water valve's 34 mm bore by 1.4 mm per side and caught its rim under
  # 2 mm / 2 deg of pose error (tune seed: 5 of 12 held). R 12 mm (the closed pair one 24 mm
  # cylinder): valve 20/20 and pipe 20/20 on the tune seed, but in the 79 mm ring-housing bore the
  # pad's edges lay 4.1 mm off the wall (contact tolerance 3 mm): refused, too few contacts.
  # R 15 mm: the closed pair needs 25.8 mm, 4.1 mm per side in the valve; the pad's edges 2.5 mm
  # off a 79 mm bore (valve 20/20, ring housing 20/20 entering closed). R 20: valve 17/20. Side
  # walls 6.2 mm at the finger's edges. The planner's pad samples stay on the pad plane
  # (ParallelGripper.pad_points). Report seed 3: docs/physics.md, sessions 13-14 (the 8 internal
  # parts of session 12 158/160 with the force-closure facing rule; YCB, T-LESS as main).
  outer_radius: 0.015
palm:
  size: [0.050, 0.160, 0.050]   # x, y, z box below the fingers
flange:
  radius: 0.032
  length: 0.020
# Contact-region tolerances (paper Eq. 1-2): d1 = alpha * finger width, d2 = alpha * finger length.
contact_scale_alpha: 1.5
