# Collision avoidance (paper §3.2.2, Eq. 10-12), internal grasps and force closure.
# Lengths in metres, times in seconds. Details in docs/collision.md.
decomposition:
  voxel: 0.0015            # grid step of the sphere-centre candidates [m]
  protrusion: 0.0015       # a sphere reaches at most this far past the surface [m] (radius = depth + protrusion)
  max_candidates: 400000   # the voxel is enlarged until the candidate grid fits this count
  occupancy_rays: 7        # odd number of rays voted for inside tests on open (non-watertight) meshes
  coverage_samples: 40000  # Monte-Carlo samples for the coverage / protrusion report
  min_coverage: 0.95       # below this, surface-centred spheres (radius = protrusion) fill walls thinner than the grid
  seed: 0
  cache_dir: ../.cache/spheres  # "" disables the cache
escape:
  grid_step: 0.001         # Eq. 12 grid spacing [m]
  grid_radius: 0.040       # lattice radius searched at grid_step; beyond it the step doubles [m]
  max_radius: 0.200        # no escape farther than this: EscapeNotFound [m]
  margin: 0.0005           # clearance added to every Minkowski ball radius [m]
  chunk: 4096              # grid points per block of the brute-force Eq. 12 (grid_signed_distance)
  # compiled grids of the escape search (measured on the industrial parts, docs/collision.md "Speed"):
  object_cell: 0.006       # smallest cell of an object's sphere grid (pair scan of Eq. 10-11) [m]
  union_cell: 0.5          # cell of the Minkowski union's grid / the radius class's largest radius
loop:
  max_iterations: 6        # plan -> check -> escape -> re-plan rounds (paper Fig. 1)
  pad_clearance: 0.0005    # the pad spheres are kept this far back from the pad face [m]
  # external grasp free but not force-closed: move along the approach by these distances
  # (positive = back off, negative = advance) and re-plan there with the depth held; the first
  # collision-free, force-closed result wins [m]
  backoff_steps: [0.003, -0.003, 0.006, -0.006, 0.010, -0.010, 0.015, -0.015, 0.020, -0.020, 0.030, -0.030, 0.040]
  backoff_close_jaw: true  # ... and when that re-plan fails, also close the jaw at the moved pose itself (not optimal)
  centre_jaw: true         # external jaw not force-closed at first contact: each finger closes to its own contact, gripper centred between
  # External grasp still not collision-free and force-closed after the first pass: restart the
  # loop (jaw retracted, no along-approach search) from the start turned about the approach by
  # these angles, keeping only turns whose pads stay over the contact region the pads are
  # matched to (the whole object for a method without a region); the first good result wins.
  resample:
    spins_deg: [0.0, 30.0, -30.0, 60.0, -60.0, 90.0, 15.0, -15.0, 45.0, -45.0]  # 0 = the given start, jaw retracted
    max_starts: 8            # budget of restarts (counted after the region filter)
    min_region_points: 3     # region points under each pad's footprint (swept along the closing axis)
  # Still nothing collision-free and force-closed on the demonstrated contact region (its faces
  # blocked by the table, or every fit there ends with a pad off the part): plan once more along
  # the demonstrated approach with the pads matched to the whole part, and keep that grasp only if
  # both pad centres lie within max_off_region_m of the region. Flagged region_fallback.
  region_fallback:
    enabled: true
    max_off_region_m: 0.030  # = d1 of Eq. 1 (contact_scale_alpha x finger width): the paper's own slack across the hand plane
floor:
  enabled: true
  clearance: 0.001         # the gripper must stay this far above the support plane [m]
force_closure:
  mu: 0.5                  # Coulomb friction coefficient pad/object
  contact_tol: 0.003       # pad sample within this of the surface is a contact [m]
  min_contacts: 3          # per finger
  # A pad sample is a contact only where the nearest surface faces the pad: its outward normal
  # within surface_facing_deg of the pad's inward direction (a rim's end face beside a bore's mouth is
  # parallel to the push and bears nothing; averaged in, it tilted the pulley's contact normals
  # 18 / 32 deg while the grasp held in physics). surface_facing_scope: all | internal | none.
  surface_facing_deg: 60.0
  surface_facing_scope: internal
internal:
  depth: 0.010             # pad centre this far inside the mouth of the hole, along its axis [m]
  # Refuse an internal grasp whose bore (circle fitted to the demonstrated wall region, across the
  # approach) is narrower than the closed finger pair's spheres (12.75 mm radial reach with the
  # default gripper) plus the object spheres' protrusion (1.5 mm) plus entry_clearance per side,
  # i.e. 28.5 mm: the collision model cannot hold the closed pair inside such a bore anywhere, so
  # every escape leaves it and the loop ends on an escaped pose (abc_obj_28 26.1 mm: 0/20, 5.5
  # escapes of ~28 mm a sample; itodd_obj_27 27.0 mm). Error bore_too_tight (docs/collision.md, session 21).
  refuse_tight_bore: true
  entry_clearance: 0.0     # [m] per side beyond the model's own need (the physics pick bench gates at 2 mm: physics.yaml)
