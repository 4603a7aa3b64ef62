# The physics cell (area: physics; loaded by cell.physics.config.load_physics_config).
# MuJoCo model of the LR Mate 200iD + the parallel gripper of gripper.yaml + the table + the part.
# Units: m, kg, s, N, rad. Every physical parameter of the simulation lives here; see docs/physics.md.
robot:
  urdf: ../../shared/data/robots/lrmate200id/lrmate200id.urdf   # relative to this file, like every config path
  # The URDF has no inertial data: stated link masses [kg] (the arm is ~25 kg per the FANUC data
  # sheet; the split over the links is an estimate). Inertia from the convex hull of each collision
  # mesh at that mass. With gravity compensation and stiff servos the exact split barely matters.
  link_masses: {link_1: 7.0, link_2: 5.5, link_3: 4.0, link_4: 3.0, link_5: 1.2, link_6: 0.3}
  # Position servo per joint (URDF order J1..J6): torque = kp (q_set - q) + kv (qd_set - qd).
  # kv is integrated implicitly (implicitfast); kp chosen for a servo bandwidth of ~100-150 rad/s
  # with the armature below (reflected motor + gearbox inertia, an estimate) at the 2 ms step.
  kp: [80000.0, 80000.0, 40000.0, 8000.0, 8000.0, 4000.0]      # [N m / rad]
  kv: [1000.0, 1000.0, 500.0, 60.0, 60.0, 30.0]                # [N m s / rad], ~critical with the armature
  armature: [1.0, 1.0, 0.5, 0.1, 0.1, 0.05]                    # [kg m^2]
  gravity_compensation: true   # the FANUC servo holds the arm against gravity (the part is not compensated)
gripper:
  # SMC pneumatic parallel gripper, ~20 mm bore at 0.5 MPa: SMC's catalogue gives an effective
  # gripping force of the order of 40 N per finger for this size (MHZ2-20D: 42 N external). The
  # paper names no model; 40 N per finger is the stated choice (docs/physics.md).
  grip_force: 40.0             # [N] per finger, the force limit of the finger actuators
  finger_kp: 2000.0            # [N/m] finger position servo; the grip target lies past the stroke end so the force saturates
  close_overtravel: 0.05       # [m] grip target beyond the closed stroke end (external) / open end (internal)
  finger_damping: 250.0        # [N s/m] slide-joint damping: closing speed ~ grip_force / damping = 0.16 m/s
  # [kg] reflected moving mass of each finger's drive on its slide: the piston, rod and
  # rack-and-pinion of the pneumatic gripper (an estimate; the finger itself is finger_mass).
  # It also keeps the step numerically sound: the slide damping x timestep / (finger_mass +
  # armature) must stay below ~2, or the implicitly integrated damping and the contact solver
  # disagree and a squeezed part chatters. With 0.0 (damping x step / mass = 6.3) the pads lost
  # contact with a pinched 514 g sugar box in 38 % of the steps (a 38 ms in-out cycle of the
  # fingers) and the box slid out during the rotation; with 0.2 (1.8): no contact lost, slip < 1 mm.
  finger_armature: 0.2
  finger_mass: 0.08            # [kg] each finger with its pad
  palm_mass: 0.5               # [kg] gripper body + flange adapter
  # [m] the open command sets the pad faces this much wider than the planned opening (clipped to
  # the stroke; an SMC gripper with stroke-adjusting stops). The planner checks the fingers at the
  # planned opening only: 0.02 made tilted grasps (approach 25 deg off vertical) press a finger
  # tip on the table; this keeps 3 mm per side against the 2 mm localisation error.
  open_margin: 0.006
  # Internal grasps enter with the fingers at the closed stroke end, whatever the bore, and the
  # grip spreads them to the wall (PickSimulator.open_half; session 13). Session 12 opened them
  # part way, the outer corners 5 mm inside the planned wall: with the rounded outer faces the
  # apex then sat 2 mm farther out than the flat face had and met CoACD pieces that fill the
  # ring housing's cavity under its 6 mm lip (tune seed: 5 of 20 knocked, 0 entering closed).
  pad_thickness: 0.003         # [m] pad slab on each finger face; the finger body behind it is recessed by this (the contact face is the pad)
  # Pad contact: each pad slab is a grid of tiles. MuJoCo gives one contact point per convex
  # pair unless the faces are nearly parallel: a single slab carried the whole grip at one corner
  # (the part's face is never exactly parallel to the pad: mesh frames, 2 deg of pose noise) and a
  # pinched part pivoted about it (a sugar box pinched flat 30 mm off its centre turned 70 deg).
  # Tiles spread the contact points over the pad as the pad's real pressure patch does.
  # The inner pad (external grasps). Session 15 tried 2 x 2 (physics CPU -33 % on the dearest
  # T-LESS picks, tune-seed verdicts all the same with 2.7 mm torsion) and did not keep it: on the
  # report seed two YCB holds near the 10 deg slip limit went over it (docs/physics.md, session 15).
  pad_grid: 3
  # Rows of the inner pad along the finger's length (session 18): pad_grid columns x pad_rows rows,
  # each tile pad.length / pad_rows long; 3 = the square 3 x 3 pad (the MJCF is main's byte for
  # byte). 3 x 2 keeps the torsion bound of the 3 x 3 pad (mean tile lever arm 7.2 mm + one tile's
  # 2.6 mm, the rule of outer_pad_rows), so pad_friction stays. Measured on recorded tune-seed picks
  # (docs/physics.md, session 18): physics CPU -4 to -12 % on T-LESS, -6 % on YCB, every verdict
  # the same, but held turns moved by up to 2.2 deg (gelatin box 3.3 -> 5.5 deg): not switched on.
  pad_rows: 3
  # sliding, torsional [m], rolling [m]: urethane pad on plastic/cardboard/metal, mu = 1.0.
  # Torsional = the friction torque of one tile's own patch about its centre, mu N x 0.383 s for a
  # uniformly pressed square of side s (s = 6.7 mm tiles: 2.6 mm). Bounds: with all tiles pressed
  # evenly the model's torque (tile lever arms + the tiles' own patches) exceeds the whole pad's
  # 0.383 x 20 mm by up to ~1.3x; a tile touched over a sliver still gets its whole patch's 2.6 mm.
  # Measured with 3x3 tiles: point torsion (0.5 mm) let a 603 g mustard bottle pinched 36 mm from
  # its centre of mass (0.21 N m) turn 88 deg in the pads; 2.6 mm: 5 deg.
  pad_friction: [1.0, 0.0026, 0.0001]
  # The outer pad (the finger's outer face: internal grasps, fingers spread in a bore) has its own
  # grid and friction (the same rule), tuned with 3 x 3 in sessions 13-14.
  outer_pad_grid: 3            # columns across the width: the chords of the rounded outer face (0.5 mm inside the R 15 arc)
  # Rows along the finger's length (session 16). 3 x 2 tiles of 6.7 x 10 mm: the pad's torsion bound
  # (all tiles evenly pressed: mean tile lever arm 7.2 mm + one tile's 2.6 mm) is the 3 x 3 pad's
  # (7.1 + 2.6 mm), so outer_pad_friction stays; the bore wall is carved into ~20 sectors per
  # stacked CoACD piece (bore_carve) and each tile touches several: the (tile, piece) pairs set
  # the physics CPU of an internal hold (abc_obj_03: 49 pairs, 98 contacts per held step).
  # Tune seed 7 (replayed, docs/physics.md session 16): 3 x 2 with pick_sleep kept every verdict of
  # abc_obj_03 (20), itodd_obj_08 (8) and YCB (120); internal CPU -17 % / -41 %.
  # Session 19: 3 x 1 (one 6.7 x 20 mm tile per chord of the rounded face). Its torsion: all three
  # tiles evenly pressed, the mean tile lever arm 4.4 mm + one tile's own patch (mu N x 0.383 rule
  # over the 6.7 x 20 mm tile: 5.4 mm) = 9.8 mm x mu N, the 3 x 3 and 3 x 2 pads' bound, so the
  # torsional coefficient is 5.4 mm. Tune seed 7 replayed (docs/physics.md, session 19):
  # abc_obj_03 20, itodd_obj_08 20, gear / jig / pipe 29 picks the same verdicts, physics CPU -13 to -28 %.
  outer_pad_rows: 1
  outer_pad_friction: [1.0, 0.0054, 0.0001]
  finger_friction: [0.3, 0.0005, 0.0001]  # aluminium finger body
  # Pad compliance (urethane): the contact impedance starts at 0.9 (the default geoms' 0.99) so
  # a 40 N grip presses the pad ~0.4-0.5 mm in and a pad a degree or two off a face touches with
  # more than its corner tile; the default contacts gave 0.02 mm.
  pad_solref: [0.004, 1.0]     # pad contact time constant [s] and damping ratio
  pad_solimp: [0.9, 0.95, 0.001, 0.5, 2.0]  # pad contact impedance (dmin, dmax, width [m], midpoint, power)
  contact_dim: 4               # 4 = sliding + torsional friction (a pinch resists turning about the closing axis)
table:
  # plane: the slab's top face as a half-space (MuJoCo's plane-convex contacts). box: the slab. Session 12:
  # the box-mesh collider (multi-point, MuJoCo 4.1) once gave a resting 13-piece jig plate a
  # contact 684 mm deep with a sideways normal and flung it at 105 m/s (session 10's jig
  # physics_unstable, reproduced); on the plane that pick is held. 46 recorded picks replayed:
  # YCB and T-LESS 21 of 21 verdicts the same, the water valve's near-threshold knocks 2 of 24
  # changed (below); physics CPU about half (docs/physics.md, session 12).
  shape: plane
  size: [1.4, 1.4, 0.05]       # [m] full x, y, z of the table slab
  center_xy: [0.4, 0.0]        # [m] in the robot base frame; its top is the cell's table_z
  friction: [0.5, 0.0005, 0.0001]
part:
  # the part's own surface (MuJoCo uses the max of each coefficient over a contact pair); rolling
  # 1 mm: with 0.1 mm a can dropped on its side was still rolling after 4 s
  friction: [0.6, 0.0005, 0.001]
  contact_dim: 6               # sliding + torsional + rolling friction (a can on its side must stop rolling)
  density: 500.0               # [kg/m^3] stated density for parts with no known mass (plastic/wood-like, hollow parts included)
  # Published masses [kg] (YCB object set, Calli et al. 2015, Table 1 / ycb-benchmarks.org).
  masses:
    002_master_chef_can: 0.414
    003_cracker_box: 0.411
    004_sugar_box: 0.514
    005_tomato_soup_can: 0.349
    006_mustard_bottle: 0.603
    007_tuna_fish_can: 0.171
    008_pudding_box: 0.187
    009_gelatin_box: 0.097
    010_potted_meat_can: 0.370
    011_banana: 0.066
    019_pitcher_base: 0.178
    021_bleach_cleanser: 1.131
    024_bowl: 0.147
    025_mug: 0.118
    035_power_drill: 0.895
    036_wood_block: 0.729
    037_scissors: 0.082
    040_large_marker: 0.0158
    052_extra_large_clamp: 0.202
    061_foam_brick: 0.028
decomposition:
  cache_dir: ../.cache/coacd
  convex_ratio: 0.95           # mesh volume / hull volume above this: one hull, no CoACD
  # Settings measured on 025_mug (16k faces): CoACD's defaults with a 16-hull merge took 480 s
  # and overfilled the cup (hull volume 2.1x the mesh's); these take ~60 s, 47 hulls, 1.4x.
  threshold: 0.1               # CoACD concavity threshold (smaller = more, tighter hulls)
  max_convex_hull: -1          # hull budget per part; -1 = no budget and no merge pass (the slow part)
  preprocess_mode: "off"       # the project's meshes are watertight: no manifold re-meshing
  preprocess_resolution: 40    # CoACD manifold pre-processing voxel resolution (if preprocess_mode is on/auto)
  resolution: 500              # CoACD sampling resolution
  mcts_nodes: 10               # CoACD tree search: nodes, iterations, depth (cost vs cut quality)
  mcts_iterations: 40
  mcts_max_depth: 2
  max_faces: 2000              # meshes are decimated (open3d quadric) to at most this many faces before CoACD
  seed: 0
  # Faithfulness (cell.physics.hulls.decompose): the pieces' union may reach at most
  # max_outward_m outside the mesh (the outward_quantile of outward_samples points on the
  # pieces; the quantile ignores single scan spikes), else CoACD runs again at threshold x
  # refine_factor, at most max_refinements times. 2 mm: below the 3 mm per side the open fingers
  # leave beyond the planned pads (gripper.open_margin / 2). Measured: the mustard bottle as one
  # piece at 0.1 reached 7.8 mm out (p99) and the open fingers pushed it on the way down (3/5
  # tune picks knocked, also planned on the true pose); at 0.03: 10 pieces, 1.5 mm, 4 s.
  max_outward_m: 0.002
  outward_quantile: 0.99
  outward_samples: 20000
  refine_factor: 0.5
  max_refinements: 3
  # Per part family (name prefix; the longest match applies). T-LESS: the electrical parts' small
  # features made threshold 0.1 cut obj_02 into 159 pieces in 549 s (151 pieces, 94 s at 1000
  # faces); measured on obj_02 at 1000 faces: 0.3 -> 5 pieces, 4 s, hull volume 1.38x the mesh's;
  # 0.2 -> 15 pieces, 7.5 s, 1.34x; 0.15 -> 23, 18 s, 1.32x; 0.05 -> 372, 136 s, 1.17x
  # (the single convex hull: 1.62x). All 15 T-LESS meshes at 0.2: docs/physics.md.
  overrides:
    # T-LESS: not refined this session (p99 2.4-5.9 mm out on obj_02/04/05/06/10/19 at 0.2; 0.1 cut
    # obj_02 into 151 pieces in 94 s, a slower physics step); no T-LESS pick failed by a knock
    tless_: {threshold: 0.2, max_faces: 1000, max_refinements: 0}
# Bores cut out of the part's convex pieces (cell.physics.hulls.carve_bores; session 15): CoACD
# cuts a ring about a bore into a few sectors with chords for inner faces, so the model's bore
# was narrower than the mesh's: 27.0 mm itodd_obj_27 by 2.7 mm per side, the 30.2 mm abc_obj_03
# by 1.6 (0.6 mm left per side at the closed finger pair's corners, 2.2 on the true part), the
# 34 mm water valve by 1.6. For a part whose hole is known (cell bench pick's internal parts:
# the manifest's or the parametric hole), the empty cylinder measured on the mesh is cut out of
# the pieces reaching into it, as sectors cut at their chords.
bore_carve:
  enabled: true
  carve_sag_m: 0.0002          # [m] the sectors' chords lie at most this far inside the carved circle
  carve_radius_margin_m: 0.00005  # [m] carved radius = the mesh's smallest distance from the axis in the span, less this
  carve_end_margin_m: 0.0005   # [m] the span ends this far above the hole's usable depth (the seat / floor below it stays)
  carve_min_sectors: 8
  carve_min_piece_m3: 1.0e-10  # [m^3] cut pieces smaller than this are dropped (0.1 mm^3)
  carve_surface_samples: 100000  # mesh surface points (with its vertices) for the empty radius
  # Session 19: the CoACD pieces stacked along a bore each give a chord-faced sector at the same
  # angle (coplanar chord faces), so a pad tile met several pieces per sector (abc_obj_03: 15-17
  # pieces under the pads). Each chord-cut sector is split this far behind its chord into a wall
  # slab and the rest, and the stacked slabs of a sector are merged where their hull reaches no
  # farther outside the mesh than the slabs do (merge_max_outward_m; a groove or a step between
  # two pieces keeps them apart). null: off (the pieces of session
  # 15). Measured with 0.002 (docs/physics.md, session 19): abc_obj_03's wall pieces 76 -> 23,
  # physics CPU -14 % on its 20 tune picks, but one held tune pick knocked (#33, 0.28 -> 3.85 deg):
  # the merged wall is the chord plane where the plain carve left patches up to 0.55 mm behind it.
  merge_slab_m: null
  # [m] a merged slab may reach at most this much farther outside the mesh than the farther of
  # its two slabs (abc_obj_03: each slab already reaches 0.13-0.55 mm outside, its chord where the
  # bore is off its axis; their merges reach exactly as far): a groove, chamfer or step between
  # the two is bridged by more and they stay apart
  merge_max_outward_m: 0.00005
  merge_samples: 2000          # surface points of a merged slab (with its vertices) checked against the mesh
  # Session 20: the exact wall prisms. Per bore sector one convex prism from the mesh's own wall
  # (its face carve_radius_margin_m in front of the mesh's nearest point in the sector) this deep
  # behind it stands in, for the robot's contacts only, for the sector's stacked chord-cut pieces
  # in front of its back face (those keep every table contact; the settling, the mass and the
  # inertia are the plain carve's). Made only where the mesh is solid behind: no point of a
  # lattice (wall_grid_m) over the prism farther than wall_max_outward_m outside the mesh (the
  # face lies within the sector's sag of the wall; a groove, slot or step fails; over the longest
  # solid run of the span: a chamfer at the mouth keeps the plain pieces). The wall itself is a box
  # (MuJoCo's box-box collider) with the prism's face. The robot meets it from the close on
  # (PickSimulator.held_wall): the entry, and every verdict up to the close, is the plain carve's.
  # Tune seed 7 replayed (docs/physics.md, session 20): abc_obj_03 20, itodd_obj_08 20, gear / jig
  # / pipe 29 picks, every verdict and knock the same, held slip within 0.52 mm / 0.91 deg; physics
  # CPU abc_obj_03 -18 % (median -27 %), itodd_obj_08 -11 %, gear / jig / pipe -22 %. Report seed 3
  # with 0.002: all 180 verdicts the same, but same-hour the jar (abc_obj_2127) +107 % and the tray
  # (abc_obj_6454) +51 % physics CPU; tune seed 7 (5 samples, same hour): abc_obj_03 -29 %, the jar
  # +62 % (as a mesh, wall_box false: +70 %): its wall is solid over short runs only, so the
  # stacked pieces were split, not replaced. With wall_min_run_m (below): tune seed 7 abc_obj_03
  # -29 %, the jar -1 %, every verdict the same; report seed 3: 179/180, all 180 verdicts as main,
  # abc_obj_03 wall median 1.67 s (main 2.28 s), 10 of 180 over 2 s (main 20).
  # Session 21 (phys2): 0.002 -> 0.001. abc_obj_03's wall is ~1.0-1.5 mm thick over its top 0.6 mm
  # (an outer chamfer), so a 2 mm prism failed the solid test there and the boxes began 0.6 mm
  # below the mouth; a pad reaching the mouth (tune pick #56, the dearest) met the plain pieces'
  # chord faces there too: 17 more (tile, piece) pairs, twice the contacts per held step. 1 mm
  # (the pads press at most ~0.55 mm in; the pieces behind the box stay the robot's) runs the
  # boxes from the mouth. Tune seed 7 replayed (docs/physics.md, session 21): every verdict and knock
  # the same; that pick's physics CPU 0.71 -> 0.39 s.
  wall_prism_m: 0.001
  wall_max_outward_m: 0.0003   # [m] the carve's sag (0.2 mm) + its radius margin (0.05 mm) + 0.05 mm (a bore off its axis bulges more)
  wall_grid_m: 0.0003          # [m]
  # [m] a sector gets its prism only where the solid run is at least this long (the pad's
  # length): a shorter one only splits the stacked pieces for the robot (abc_obj_2127: runs of
  # 1-11 % of the span, the wall tapered; its held phases got 1.6x dearer without this)
  wall_min_run_m: 0.02
  wall_box: true               # the wall a box with the prism's face (box-box collider); false: the prism as a convex mesh
  # Session 21 (phys2): a run over the whole carved span makes a prism even when shorter than
  # wall_min_run_m: itodd_obj_08's bore is carved over 10.5 mm only (the pulley's hub below), solid
  # over all of it in 23 of 26 sectors, and got no prism; with it 23 boxes, its pads meet 8 boxes
  # + 10 pieces instead of 20 pieces (held contacts 50 -> 34). Tune seed 7 replayed: every verdict
  # and knock the same, itodd_obj_08 held phases -17 % CPU.
  wall_whole_span: true
# Session 21: flat faces of the mesh that CoACD cut into several coplanar pieces (T-LESS at
# threshold 0.2: tless_obj_10's two pinch faces 5-6 pieces each). A pad tile pressed on such a
# face met every piece under it, and MuJoCo's multi-point contacts gave it up to 4 points from
# each (session 20: 120-136 pad contacts per held step, the physics CPU tails). Every piece of
# such a face is cut slab_m behind it into a face slab and the rest; the slabs are merged into
# their convex hull wherever the hull adds nothing outside the mesh to them (a groove, step or
# gap between two faces keeps them apart) and stays within solver.max_hull_vertices. The robot
# meets the merged slabs and the rests from the close on (PickSimulator.held_wall, as the bore's
# wall prisms; the service's PhysicsRobot / PhysicsServo switch at the close and open too): the
# approach, the knock check, the settling, the mass and the inertia are the pieces'. A face is a
# facet whose centroid and corners lie on the mesh; a merge must keep every rest within the hull
# cap. Parts with carved bores keep their pieces (their held phases are on the bore's wall).
# Tune seed 7 replayed (docs/physics.md, session 21): T-LESS 60 and YCB 120 verdicts the same,
# held turns within 0.9 deg; tless_obj_19 op2 pad contacts 136 -> 98, physics CPU -11 %; on.
face_slab:
  slab_m: 0.002                # [m] (null: off); deeper than the pads press in (~0.5 mm at 40 N)
  min_face_area_m2: 2.0e-5     # [m^2] 20 mm^2 (a pad tile is 6.7 x 6.7 mm = 45 mm^2)
  on_surface_m: 0.0001         # [m] a facet's centroid this close to the mesh's surface lies on a face of the mesh
  coplanar_deg: 0.5            # [deg]
  coplanar_offset_m: 0.0001    # [m]
  max_outward_m: 0.00005       # [m] a merged slab's face points farther outside the mesh must lie within a slab it joins; no point farther out than its slabs + this
  samples: 2000
solver:
  timestep: 0.002              # [s] physics step (4 per 8 ms controller cycle); 0.001 halves penetration and slip, at twice the cost
  integrator: implicitfast
  cone: elliptic
  # Newton solver: at most this many iterations per step, stopping at this relative improvement.
  # Session 19 (MuJoCo's timers, the dearest T-LESS holds): a held step takes 1-7 iterations
  # warm-started (mean 2.9-3.7, p90 4-5; >= 10 in 0.05 % of the steps), so the cap is never the
  # limit (10: slip within 0.1 mm, no gain); 1e-7 / 1e-6 moved held turns by up to 1.2 / 2.0 deg
  # with no CPU gain (docs/physics.md, session 19).
  iterations: 50
  tolerance: 1.0e-8
  # Newton's exact line search: at most ls_iterations evaluations, to ls_tolerance (MuJoCo's
  # defaults, the values main compiled with). A held step evaluates ~15 in all (~5 per iteration);
  # session 18: 5 lost 4 of 4 holds, 0.1 kept them and gained nothing.
  ls_iterations: 50
  ls_tolerance: 0.01
  # MuJoCo's native convex collision (GJK / EPA, on by default in 4.1; off, libccd: the narrow
  # phase +75 %) of every mesh / box pair: at most ccd_iterations, to ccd_tolerance [m] (MuJoCo's
  # defaults). Session 19: 20 iterations or 1e-4 m gave the same holds bit for bit (no pair gets
  # there), 10 within 0.03 mm, 5 lost multi-point contacts (41 -> 24 on a held tless_obj_05).
  ccd_iterations: 35
  ccd_tolerance: 1.0e-6
  noslip_iterations: 0
  # friction-to-normal impedance ratio (not the friction coefficient): MuJoCo's friction is soft,
  # a held part creeps under a steady load at a speed set by this. Measured (2x2 tiles, point torsion):
  # a sugar box pinched 60 mm off its centre of mass turned 15 deg in the grip over the lift and turn at 10, 7 deg at 30, 3 deg at 100
  # (the pads hold ~0.6 N m statically at mu = 1, 40 N). MuJoCo recommends large values for grasping.
  impratio: 100.0
  solref: [0.004, 1.0]         # contact time constant [s] (>= 2 timesteps) and damping ratio
  solimp: [0.99, 0.995, 0.001, 0.5, 2.0]  # impedance: high dmax keeps grip penetration sub-mm
  gravity: [0.0, 0.0, -9.81]
  max_hull_vertices: 64        # MuJoCo collides each mesh as its convex hull, capped at this many vertices (speed)
  disable: []                  # MuJoCo disable flags by name, e.g. [contact] (tests prove the outcome needs the contact dynamics)
  enable: []                   # MuJoCo enable flags by name
  # MuJoCo's island sleeping from the end of place until the wake guard, never while settling (PickSimulator._sleep):
  # the untouched part at rest is not solved (its table contacts: the pulley itodd_obj_08, 356
  # pieces, 130-179 contacts, ~1 ms per pre-grasp step). Session 16 let it sleep until a finger touched
  # it: on report seed 3 a finger entering the bore knocked the sleeping abc_obj_03 3.71 mm where
  # the awake part moves 0.55 mm on the same trajectory. Session 17's wake guard: it sleeps only
  # while no robot body can come near, then sleeping is off for the rest of the pick. Session 17 left it off: on
  # report seed 3 the guarded pick knocked the same part 3.70 mm; the awake part creeps 0.5 mm
  # between 1.0 and 1.5 s (after place, before any finger is near), and sleeping froze it before
  # the creep (docs/physics.md, session 17). Not equivalent for a part not yet at rest.
  # Session 18: on, behind the gate of place (PickSimulator._sleep_gate, the two keys below).
  pick_sleep: true
  sleep_tolerance: 0.001       # [m/s, rad/s] MuJoCo's sleep_tolerance (its default)
  # [m] the wake guard (session 17, PickSimulator._robot_near_part), checked every controller cycle:
  # the part may sleep on only while every robot body's bounding box is farther from every piece's
  # than this plus twice the body's travel in the last cycle (a body cannot double its speed in
  # 8 ms); else, and at the close at the latest, the part is woken and sleeping is off for the rest
  # of the pick, so every contact with it is solved awake.
  sleep_wake_distance_m: 0.02
  # The gate of place (session 18, PickSimulator._sleep_gate): the placed part may sleep only if
  # (1) it rests on at least this many table contacts: only there does sleeping pay (the pulley
  # itodd_obj_08 lying on its face: 97-179 on the tune seed; every other benched part <= 28, whose
  # resting solve costs about what the wake guard does; the parts under it stay main's, step for
  # step) ...
  sleep_min_table_contacts: 50
  # [m] ... and (2) its centre of mass lies at least this far inside the convex hull of those
  # contacts (along gravity): statically supported, not balanced on an edge, a rim or one point by
  # soft rolling friction. Such a part can creep with nothing near: abc_obj_03 #47 (seed 3) rests
  # on one contact and crept 0.55 mm 1.0-1.5 s after placement (docs/physics.md, sessions 17-18).
  # A displacement threshold does not tell that creep (~0.005 mm per 0.1 s before it) from the
  # pulley's contact jitter at rest (up to 0.034 mm per 0.1 s on the tune seed).
  sleep_support_margin_m: 0.002
  # MuJoCo's multi-point convex contacts (multiccd, on in 4.1) in the held phases of an external
  # grasp, from the close on (session 20, PickSimulator.run_pick; false: one contact point per
  # (pad tile, part piece) pair there). Why the dearest T-LESS picks cost 2-3x the median: the
  # pads press fully on a flat face that CoACD cut into several coplanar pieces (tless_obj_10 /
  # _19, narrow pinches: 12-17 of 18 tiles on 6-8 pieces), and each piece under a tile gives its
  # own 3-4 points: 120-136 pad contacts per hold step where a median pick has 20-30. Tune seed 7
  # replayed (docs/physics.md, session 20): false kept all 60 T-LESS verdicts (CPU -22 %, the
  # dearest -27 to -55 %, none over 2 s) but on YCB turned held parts more (19 of 115 holds by
  # > 1 deg, none less) and slipped one (025_mug #107, 5.5 -> 10.6 deg): the corner points carry
  # torsion the tiles' torsion rule (pad_friction) leaves out. Raising the tile torsion to the
  # multi-point tile's own (5.4 mm) held the four mustard slips of the tune seed. So true (main's
  # physics) until a torsion between the two is tuned on seed 7 and reported.
  # Before the close, internal grasps (the outer pad in carved bores) and the settling always keep
  # the model's own setting; the table is a plane, whose contacts multiccd never changes.
  external_grip_multiccd: true
settle:
  drop_height: 0.02            # [m] lowest point of the randomly turned part above the table at release
  max_time: 4.0                # [s] simulated time allowed to come to rest
  rest_speed: 0.002            # [m/s] and [rad/s]: at rest when the pose moved less than this on average ...
  rest_time: 0.3               # [s] ... over a window this long
  attempts: 4                  # random orientations tried before the part counts as never at rest
  place_time: 0.1              # [s] settling after a rest pose is put at a placement (contacts established)
  # Session 21 (PickSimulator._rest_stable, docs/physics.md): a rest found above is accepted only
  # if it is stable. param_water_pipe #45 (internal, seed 11) came to rest on one table contact
  # (balanced on its rim by soft friction), was placed there and fell over 0.9 s later with nothing
  # near, charged to the planner as knocked_before_close. Stable at once: the centre of mass
  # (along gravity) at least stable_support_margin_m inside the convex hull of the table contacts.
  # Else (an edge, a rim, a line or one point: a cylinder on its side, a ball, a part balanced)
  # the part is released at that pose at rest as place does and run awake for stable_time; it must
  # move less than stable_max_m and turn less than stable_max_deg (a third of evaluate.knock_*),
  # else the rest is rejected and the part settles on from where it went (no random number drawn,
  # so every accepted rest and the draws after it are main's, bit for bit).
  stable_check: true
  stable_support_margin_m: 0.002
  stable_time: 1.5
  stable_max_m: 0.001
  stable_max_deg: 1.0
evaluate:
  hold_time: 2.0               # [s] hold after the 90 deg rotation
  slip_max_m: 0.010            # success: slip relative to the gripper at most this ...
  slip_max_deg: 10.0           # ... and at most this [deg]
  knock_m: 0.003               # the part moved more than this before the close: knocked [m]
  knock_deg: 3.0               # ... or turned more than this [deg]
  held_window: 0.05            # [s] a finger touched the part within this long ago counts as on it (mesh contacts flicker)
  penetration_m: 0.003         # a contact deeper than this is flagged as penetration [m]
  joint_limit_slack: 0.01      # [rad] measured joints beyond the URDF limits by more than this fail the sample
  table_contact_force: 1.0     # [N] a robot-table contact above this is a hit (arm_collision)
  # [m/s] a part moving faster than this was not moved by the pick (the TCP moves < 1 m/s) but by
  # a failed constraint solve: the sample is physics_unstable, not a knock or a drop. Seen once:
  # the parametric gear (24 hulls, 96 table contacts) resting untouched on the table got 103 m/s
  # in one step; more solver iterations, no warm start or a 1 ms step did not remove it.
  unstable_speed: 5.0
path_check:                    # arm-path collision check of a planned trajectory (cell.physics.pathcheck)
  stride: 3                    # check every this many controller samples (24 ms at 8 ms)
  part_table_tolerance: 0.005  # [m] a held part this far into the table is a collision (it starts resting on it, the localised pose is off by the pose noise)
  screen_clearance_m: 0.001    # [m] screen every checked pose at once by bounding boxes (arm kinematics in one pass, a lower bound per judged pair); MuJoCo collides only the poses whose bounds are not this far past their threshold (same first collision as without; null = off)
# Fixed boxes in the cell besides the table (fixtures, a tray, a fence post), robot base frame:
# in the physics model (a robot geom pressing on one = arm_collision) and in the arm-path check
# (a robot geom or the held part in one = a collision). The real cell's layout is not known to
# this project: none configured. Example:
#   - {name: fixture, center: [0.45, 0.25, -0.28], size: [0.10, 0.10, 0.10], rpy: [0.0, 0.0, 0.0]}
obstacles: []
bench:                         # cell bench pick
  region_x: [0.36, 0.52]       # [m] placements: uniform x in the base frame ...
  region_y: [-0.12, 0.12]      # [m] ... and y
  max_approach_deg: 75.0       # a demo approach mapped farther than this from straight down is skipped (top-mounted gripper)
  # --samples N: at most this x N draws per object. 10 (before session 12) stopped the internal
  # parts short of 20: in session 10's seed-3 run the water pipe stood on its demonstrated mouth
  # in 2 of 50 drops (on its side otherwise), the jar in 5 of 46. A part that reaches N sooner
  # stops where it did (the same random stream), so the YCB / T-LESS draws are unchanged.
  max_draws_per_sample: 40
  # [m] internal-grasp parts: the closed finger pair (gripper entry_diameter, 25.84 mm with the
  # R 15 fingers) must clear the bore by at least this per side, the translation error of the
  # localisation the targets are stated at (2 mm / 2 deg), else the part is not benched
  # (demo_refused:hole_too_tight). A rigid closed pair with less clearance strikes the rim when the
  # bore is off by the error: Monte Carlo of the bench's draw (session 15, docs/physics.md) on the
  # exact bores: itodd_obj_27 (0.57 mm per side) clears in 2.6 % of the 2 mm / 2 deg draws,
  # abc_obj_28 (0.12 mm) in 0 %, abc_obj_03 (2.16 mm) in 89 %, the water valve (4.1 mm) in 100 %.
  internal_entry_clearance_m: 0.002
