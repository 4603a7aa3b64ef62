# Grasp planning parameters (paper §3.2.1, Algorithm 1; details in docs/grasp.md).
object_sampling:
  spacing: 0.002          # mean distance between object surface samples [m]
  max_points: 60000       # cap for very large objects
  seed: 0
  crease_deg: 15.0        # smooth normals only where they stay this close to the face normal
metric:
  lambda_mm: 10.0         # E_total = E_p + λ·E_n (Table 1), λ in mm
lfd:
  omega: 1.5              # approach-penalty weight ω of Eq. 5/8 (×(pad samples · pad length²))
  normal_weight: 0.02     # weight of the E_n rows in the least squares [m] (= λ)
  damping: 0.05           # Levenberg damping relative to the pad rows (keeps free directions put)
  max_step_m: 0.01        # trust region of one pose step: translation [m] ...
  max_step_rad: 0.1       # ... and rotation [rad]; Eq. 6 holds for small steps only
  max_iterations: 60
  delta_err: 0.01         # an iteration improves when the error drops by more than this [mm]
  patience: 2             # stop after this many iterations without improvement
  polish: true            # second phase matched like the metric (nearest point, no region)
  match_radius: 0.04      # correspondences farther than this from a pad point are ignored [m]
  open_clearance: 0.008   # initial pad clearance on each side of the contact region [m]
  anchor_weight: 0.01     # soft prior: pad midpoint near the demonstrated grasp point (0 = off)
  match_neighbours: 4     # nearest candidates examined per pad sample
  opposing_cos: -0.3      # a match counts only if n_pad · n_obj < this (faces roughly oppose)
lfd_resample:             # LfD-ISF out of a local optimum (cell.grasp.isf.plan_lfd)
  accept_E_total_mm: 4.0  # the first run is kept when converged, both pads in contact and below this
  spins_deg: [90.0, 45.0, 135.0, 30.0, 60.0, 120.0, 150.0]  # restarts: start turned about the approach
  max_approach_deg: 5.0   # a restart may not turn the approach farther from the demonstration ...
  max_offset_m: 0.025     # ... nor move the pad midpoint farther from the grasp point (or than run 1)
isf:
  clusters: 12            # k-means clusters of the object cloud for guided sampling
  max_restarts: 72        # budget of initial poses
  accept_E_total_mm: 4.0  # a converged run below this error is accepted at once
  min_contact_share: 0.5  # share of each finger's pad points that must be in contact
  contact_tol: 0.003      # pad point within this of the surface counts as in contact [m]
  seed: 0
