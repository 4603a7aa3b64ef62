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
palm:
  size: [0.050, 0.160, 0.050]   # x, y, z box below the fingers
flange:
  radius: 0.032
  length: 0.020
# Contact-region tolerances (paper Eq. 1-2): d1 = alpha * finger width, d2 = alpha * finger length.
contact_scale_alpha: 1.5
