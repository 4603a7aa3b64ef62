"""The physics cell as a MuJoCo model (MJCF built in code from the project's own descriptions).

- the LR Mate 200iD from its URDF (``physics.robot.urdf``): the joint chain, origins, axes and
  limits as written there; each link's collision mesh (MuJoCo collides it as its convex hull);
  stated link masses (the URDF has none); a position + velocity servo per joint;
- the parallel gripper of ``config/gripper.yaml`` on the URDF's ``tool0`` (= the project's
  ``flange``) at ``gripper2flange``: flange disc, palm box, two fingers on prismatic joints (the
  fingers mirrored by an equality constraint, as the SMC gripper's rack-and-pinion does), a pad on
  both faces of each finger, each finger pushed by a force-limited actuator;
- the table slab, its top at the cell's ``table_z``, and the cell obstacles (``physics.obstacles``:
  fixed boxes in the base frame);
- the part as its convex pieces (:mod:`cell.physics.hulls`) on a free joint, with its published
  mass or the stated density.

World frame = the robot ``base`` frame (REP-103, z up; ``base`` = ``base_link`` + 0.330 m).
Contacts: robot geoms touch the table and the part, never each other; the part touches the table
and the robot.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cell.errors import ConfigError
from cell.transforms import invert_transform, make_transform

from .config import PhysicsConfig, resolve

# contype / conaffinity bits: a pair collides when one's type meets the other's affinity
ENV, PART, ROBOT = 1, 2, 4
# the part's pieces that collide with the table only / the robot only (bore wall prisms, session 20)
PART_TABLE_ONLY, PART_ROBOT_ONLY = 16, 32
ARM_JOINTS = ("joint_1", "joint_2", "joint_3", "joint_4", "joint_5", "joint_6")
FINGERS = ("finger1", "finger2")


def rpy_matrix(rpy) -> np.ndarray:
    """URDF roll-pitch-yaw [rad] -> rotation matrix, R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def _quat(r: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) -> MuJoCo quaternion (w, x, y, z)."""
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(r, float).ravel())
    return q


def _f(v) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.ravel(v))


@dataclass
class UrdfJoint:
    name: str
    kind: str
    parent: str
    child: str
    origin: np.ndarray  # child2parent (4, 4)
    axis: np.ndarray
    lower: float
    upper: float


@dataclass
class Urdf:
    """The parts of a URDF the physics model needs."""

    path: Path
    joints: list[UrdfJoint]
    collision_mesh: dict[str, Path]  # link -> collision mesh file

    def child_joint(self, link: str) -> list[UrdfJoint]:
        return [j for j in self.joints if j.parent == link]


def read_urdf(path: str | Path) -> Urdf:
    """Joints (origins, axes, limits) and per-link collision meshes of a URDF (mesh paths
    relative to the URDF file)."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"physics.robot.urdf: not found: {p}")
    root = ET.parse(p).getroot()
    meshes = {}
    for link in root.findall("link"):
        m = link.find("collision/geometry/mesh")
        if m is not None:
            meshes[link.get("name")] = (p.parent / m.get("filename")).resolve()
    joints = []
    for j in root.findall("joint"):
        o = j.find("origin")
        xyz = [float(v) for v in (o.get("xyz", "0 0 0") if o is not None else "0 0 0").split()]
        rpy = [float(v) for v in (o.get("rpy", "0 0 0") if o is not None else "0 0 0").split()]
        ax = j.find("axis")
        axis = np.array([float(v) for v in ax.get("xyz").split()]) if ax is not None else np.zeros(3)
        lim = j.find("limit")
        lo = float(lim.get("lower", "nan")) if lim is not None else float("nan")
        hi = float(lim.get("upper", "nan")) if lim is not None else float("nan")
        joints.append(UrdfJoint(j.get("name"), j.get("type"), j.find("parent").get("link"),
                                j.find("child").get("link"), make_transform(rpy_matrix(rpy), xyz), axis, lo, hi))
    return Urdf(p, joints, meshes)


@dataclass
class PartSpec:
    """The part in the model: name, convex pieces (object frame [m]) and mass [kg]."""

    name: str
    hulls: list  # list of (vertices (V, 3), faces (F, 3)): the pieces the table (and settling) meets
    mass: float
    volume: float
    mass_source: str  # "published" | "density"
    # session 20 (bore_carve.wall_prism_m): indices into hulls the robot does not collide with,
    # and the pieces only the robot collides with (no mass): the bore's wall prisms
    table_only: tuple = ()
    robot_only: list = field(default_factory=list)
    robot_boxes: list = field(default_factory=list)  # (centre (3,), axes (3, 3) columns, half sizes (3,)) [m]


@dataclass
class CellModel:
    """A compiled physics cell and the geom / joint / actuator indices the simulator reads."""

    model: object  # mujoco.MjModel
    xml: str
    table_z: float
    arm_qpos: np.ndarray        # qpos addresses of J1..J6
    arm_dof: np.ndarray         # dof addresses of J1..J6
    finger_qpos: np.ndarray     # qpos addresses of finger1, finger2
    part_qpos: int | None       # first qpos address of the part's free joint
    part_dof: int | None
    arm_pos_act: np.ndarray     # actuator ids: position servo per joint
    arm_vel_act: np.ndarray     # actuator ids: velocity servo per joint
    finger_act: np.ndarray      # actuator ids of the two fingers
    geoms: dict = field(default_factory=dict)  # role -> set of geom ids
    tcp_site: int = -1
    part_body: int = -1
    joint_lower: np.ndarray = None
    joint_upper: np.ndarray = None
    part: PartSpec | None = None


def part_spec(name: str, mesh, cfg: PhysicsConfig, bores=()) -> PartSpec:
    """The part's convex pieces (CoACD, cached) and its mass: published if known, else
    ``part.density`` x the mesh's volume (the pieces' when it is not watertight). ``bores``
    (:class:`cell.physics.hulls.Bore`): holes of the part cut out of the pieces
    (``bore_carve``; the empty cylinder measured on the mesh, :func:`cell.physics.hulls.carve_bores`)."""
    import dataclasses

    import trimesh

    from .hulls import WallPrism, bore_radius, carve_bores_split, decompose, face_slabs, signed_distance, surface_points

    h = decompose(mesh, cfg.decomposition.for_part(name))
    hulls, volume = h.hulls, h.volume
    table_only, robot_only, robot_boxes = (), [], []
    bc = cfg.bore_carve
    if bores and bc.enabled:
        spans = [dataclasses.replace(b, depth=b.depth - bc.carve_end_margin_m) for b in bores]
        surface = surface_points(mesh, bc.carve_surface_samples)  # one sampling for every bore and the prisms
        radii = [bore_radius(mesh, b, bc.carve_surface_samples, surface) - bc.carve_radius_margin_m for b in spans]
        outward = signed_distance(mesh) if (bc.merge_slab_m is not None or bc.wall_prism_m is not None) else None
        prism = None
        if bc.wall_prism_m is not None and bc.merge_slab_m is None:
            prism = WallPrism(bc.wall_prism_m, bc.wall_max_outward_m, bc.wall_grid_m, bc.carve_radius_margin_m,
                              surface, outward, bc.wall_box, bc.wall_min_run_m, bc.wall_whole_span)
        tagged = carve_bores_split(hulls, radii, spans, bc.carve_sag_m, bc.carve_min_sectors, bc.carve_min_piece_m3,
                                   bc.merge_slab_m, bc.merge_max_outward_m, outward, bc.merge_samples, prism)
        kept = [(p, tag) for p, tag in tagged if tag in ("both", "table")]
        hulls = [p for p, _ in kept]
        table_only = tuple(i for i, (_, tag) in enumerate(kept) if tag == "table")
        robot_only = [p for p, tag in tagged if tag == "robot"]
        robot_boxes = [p for p, tag in tagged if tag == "robot_box"]
        volume = float(sum(trimesh.Trimesh(v, f, process=False).volume for v, f in hulls))
    elif cfg.face_slab.slab_m is not None and len(hulls) > 1:
        # session 21: the flat faces split into coplanar pieces as one slab each for the robot
        # (from the close on; the pieces keep the table, the mass and the inertia)
        fs, sdf = cfg.face_slab, signed_distance(mesh)
        if sdf is not None:
            table_only, robot_only = face_slabs(hulls, sdf, fs.slab_m, fs.min_face_area_m2, fs.on_surface_m,
                                                fs.coplanar_deg, fs.coplanar_offset_m, fs.max_outward_m,
                                                cfg.solver.max_hull_vertices, fs.samples, bc.carve_min_piece_m3)
    m = cfg.mass_of(name)
    if m is not None:
        return PartSpec(name, hulls, float(m), volume, "published", table_only, robot_only, robot_boxes)
    vol = h.mesh_volume if np.isfinite(h.mesh_volume) else volume
    return PartSpec(name, hulls, float(cfg.part.density * vol), volume, "density", table_only, robot_only, robot_boxes)


def build_xml(cfg: PhysicsConfig, gripper, table_z: float, part: PartSpec | None = None,
              obstacles=()) -> str:
    """The MJCF text of the cell.

    Parameters
    ----------
    cfg : PhysicsConfig
    gripper : cell.model.gripper.ParallelGripper
    table_z : float
        Table top in the robot base frame [m].
    part : PartSpec, optional
        The part on a free joint (placed later through its qpos); None: no part.
    obstacles : sequence of ObstacleConfig
        Fixed boxes (base frame) colliding with the robot and the part like the table.
    """
    urdf = read_urdf(resolve(cfg.robot.urdf))
    s, g, rc = cfg.solver, cfg.gripper, cfg.robot
    gc = gripper.config
    robot_col = f'contype="{ROBOT}" conaffinity="{ENV | PART}"'
    out = ['<mujoco model="physics_cell">',
           '<compiler angle="radian" autolimits="true" inertiafromgeom="true"/>',
           f'<option timestep="{s.timestep}" integrator="{s.integrator}" cone="{s.cone}" '
           f'iterations="{s.iterations}" tolerance="{s.tolerance}" ls_iterations="{s.ls_iterations}" '
           f'ls_tolerance="{s.ls_tolerance}" ccd_iterations="{s.ccd_iterations}" ccd_tolerance="{s.ccd_tolerance}" '
           f'noslip_iterations="{s.noslip_iterations}" '
           f'impratio="{s.impratio}" gravity="{_f(s.gravity)}">']
    if s.disable or s.enable:
        out.append("<flag " + " ".join([f'{name}="disable"' for name in s.disable]
                                       + [f'{name}="enable"' for name in s.enable]) + "/>")
    out += ["</option>",
            f'<default><geom solref="{_f(s.solref)}" solimp="{_f(s.solimp)}" condim="3"/></default>',
            "<asset>"]
    for link, mesh in urdf.collision_mesh.items():
        out.append(f'<mesh name="m_{link}" file="{mesh}" inertia="convex" maxhullvert="{s.max_hull_vertices}"/>')
    if part is not None:
        for i, (v, _) in enumerate(part.hulls):
            out.append(f'<mesh name="part_{i}" vertex="{_f(v)}" inertia="convex" maxhullvert="{s.max_hull_vertices}"/>')
        for i, (v, _) in enumerate(part.robot_only):
            out.append(f'<mesh name="part_r{i}" vertex="{_f(v)}" inertia="convex" maxhullvert="{s.max_hull_vertices}"/>')
    out.append("</asset>")
    out.append("<worldbody>")
    tx, ty, tz = cfg.table.size
    cx, cy = cfg.table.center_xy
    if cfg.table.shape == "plane":
        # the slab's top face as a half-space (the part rests far inside its extent): a
        # plane-convex contact is MuJoCo's cheapest, the slab's box-mesh pairs were most of the
        # narrow phase while a many-piece part rested on it
        out.append(f'<geom name="table" type="plane" size="{tx / 2} {ty / 2} {tz / 2}" '
                   f'pos="{cx} {cy} {table_z}" friction="{_f(cfg.table.friction)}" '
                   f'contype="{ENV}" conaffinity="{PART | ROBOT}"/>')
    else:
        out.append(f'<geom name="table" type="box" size="{tx / 2} {ty / 2} {tz / 2}" '
                   f'pos="{cx} {cy} {table_z - tz / 2}" friction="{_f(cfg.table.friction)}" '
                   f'contype="{ENV}" conaffinity="{PART | ROBOT}"/>')
    for o in obstacles:
        out.append(f'<geom name="obstacle/{o.name}" type="box" size="{_f(np.asarray(o.size) / 2)}" '
                   f'pos="{_f(o.center)}" quat="{_f(_quat(rpy_matrix(o.rpy)))}" friction="{_f(cfg.table.friction)}" '
                   f'contype="{ENV}" conaffinity="{PART | ROBOT}"/>')

    # world = base: base_link sits at base2base_link^-1
    to_base = [j for j in urdf.joints if j.kind == "fixed" and j.parent == "base_link" and j.child == "base"]
    base_link2world = invert_transform(to_base[0].origin) if to_base else np.eye(4)
    grav = ' gravcomp="1"' if rc.gravity_compensation else ""
    arm_index = {n: i for i, n in enumerate(ARM_JOINTS)}

    def body(link: str, link2parent: np.ndarray, depth: int) -> None:
        out.append(f'<body name="{link}" pos="{_f(link2parent[:3, 3])}" quat="{_f(_quat(link2parent[:3, :3]))}"{grav if depth else ""}>')
        if link in urdf.collision_mesh:
            mass = rc.link_masses.get(link)
            mass_attr = f' mass="{mass}"' if mass is not None else ' mass="0"' if depth == 0 else ""
            if depth and mass is None:
                raise ConfigError(f"physics.robot.link_masses has no mass for '{link}'")
            out.append(f'<geom name="robot/{link}" type="mesh" mesh="m_{link}"{mass_attr} {robot_col}/>')
        if link == "tool0":
            gripper_body()
        for j in urdf.child_joint(link):
            out_j = len(out)
            body(j.child, j.origin, depth + 1)
            if j.kind in ("revolute", "continuous"):
                k = arm_index[j.name]
                rng = f' range="{j.lower} {j.upper}"' if j.kind == "revolute" else ""
                out.insert(out_j + 1, f'<joint name="{j.name}" type="hinge" axis="{_f(j.axis)}"{rng} '
                                      f'armature="{rc.armature[k]}" limited="false"/>')
            elif j.kind != "fixed":
                raise ConfigError(f"URDF joint {j.name}: type {j.kind} not supported")
        out.append("</body>")

    def gripper_body() -> None:
        t = gripper.gripper2flange
        out.append(f'<body name="gripper" pos="{_f(t[:3, 3])}" quat="{_f(_quat(t[:3, :3]))}"{grav}>')
        fc, fr, fl = gripper.flange_cylinder()
        palm = next(b for b in gripper.boxes(gripper.d_max) if b.name == "palm")
        out.append(f'<geom name="robot/flange" type="cylinder" size="{fr} {fl / 2}" pos="{_f(fc)}" mass="{g.palm_mass / 2}" {robot_col}/>')
        out.append(f'<geom name="robot/palm" type="box" size="{_f(palm.size / 2)}" pos="{_f(palm.center)}" mass="{g.palm_mass / 2}" {robot_col}/>')
        out.append('<site name="tcp" pos="0 0 0" size="0.003"/>')
        tip = gc.pad.length / 2
        fz = tip - gc.finger.length / 2
        for k, name in enumerate(FINGERS):
            sgn = 1.0 if k == 0 else -1.0
            pt = g.pad_thickness
            th = gc.finger.thickness
            # body frame: the joint value q is the inner (external-grasp) pad face's distance from
            # the gripper's centre plane; the finger lies outside it, its outer face at
            # q + thickness. Each face carries a pad slab of pad_thickness over the pad area; the
            # finger body is recessed behind both slabs (a thin slab fully inside a part would
            # give ill-defined contact normals).
            out.append(f'<body name="{name}"{grav}>')
            out.append(f'<joint name="{name}" type="slide" axis="0 {sgn} 0" range="{gripper.d_min / 2} {gripper.d_max / 2}" '
                       f'damping="{g.finger_damping}" armature="{g.finger_armature}"/>')
            body_t = th - 2 * pt
            if body_t <= 0:
                raise ConfigError("physics.gripper.pad_thickness must be below half the finger thickness")
            rounded = gc.finger.outer_radius is not None
            body_geom = (f'mass="{g.finger_mass * 0.8}" friction="{_f(g.finger_friction)}" condim="{g.contact_dim}" '
                         f'priority="1" {robot_col}')
            if rounded:
                # the finger body behind both pads, a box (session 14: box-hull pairs cost less
                # than mesh-hull ones): across the full width from the inner pad's back up to
                # half a pad thickness under the outer arc's ends at the finger's edges
                # (gripper.outer_setback): inside the rounded profile, and in a bore narrower
                # than the arc (which it touches with the arc's ends) the outer pad's edge tiles
                # touch first, not the aluminium body
                y1 = th - float(gripper.outer_setback(gc.finger.width / 2)) - pt / 2
                if y1 <= pt:
                    raise ConfigError("gripper finger.outer_radius leaves no finger body behind the inner pad")
                out.append(f'<geom name="robot/{name}" type="box" size="{gc.finger.width / 2} {(y1 - pt) / 2} {gc.finger.length / 2}" '
                           f'pos="0 {sgn * (pt + y1) / 2} {fz}" {body_geom}/>')
            else:
                out.append(f'<geom name="robot/{name}" type="box" size="{gc.finger.width / 2} {body_t / 2} {gc.finger.length / 2}" '
                           f'pos="0 {sgn * (pt + body_t / 2)} {fz}" {body_geom}/>')
            # each pad slab is a tiling of boxes (the inner pad pad_grid across the width x
            # pad_rows along the length, session 18): one convex pair gives one
            # contact point, so a single slab carried the whole grip at one corner and a pinched
            # part pivoted about it; the tiles spread the contacts over the pad's patch
            # (the inner, external-grasp, pad and the outer, internal-grasp, pad each their own
            # grid and friction: the torsional friction is one tile's own patch)
            # (the outer pad: outer_pad_grid columns across the width, the chords of the rounded
            # face, in outer_pad_rows rows along the length; session 16)
            for side, y, n, rows, fr in (("in", pt / 2, g.pad_grid, g.pad_rows, g.pad_friction),
                                         ("out", th - pt / 2, g.outer_pad_grid, g.outer_pad_rows, g.outer_pad_friction)):
                tw, tl = gc.pad.width / n, gc.pad.length / rows
                pad_contact = (f'friction="{_f(fr)}" condim="{g.contact_dim}" priority="1" '
                               f'solref="{_f(g.pad_solref)}" solimp="{_f(g.pad_solimp)}"')
                for ix in range(n):
                    for iz in range(rows):
                        px, pz = -gc.pad.width / 2 + (ix + 0.5) * tw, -gc.pad.length / 2 + (iz + 0.5) * tl
                        tile = f'name="robot/{name}_pad_{side}_{ix}{iz}"'
                        mass = f'mass="{g.finger_mass * 0.1 / (n * rows)}"'
                        if side == "out" and rounded:
                            # the outer pad follows the outer face's arc: each tile a box of
                            # pad_thickness whose outer face is the arc's chord over the tile's
                            # share of the width (never outside the arc; at most
                            # R (1 - cos(half the chord's angle)) inside it, 0.5 mm at R 15 mm
                            # with 3 tiles)
                            c, ang = _chord_tile(gripper, pt, -gc.pad.width / 2 + ix * tw, tw)
                            quat = _f([math.cos(sgn * ang / 2), 0.0, 0.0, math.sin(sgn * ang / 2)])
                            out.append(f'<geom {tile} type="box" size="{tw / 2 / math.cos(ang)} {pt / 2} {tl / 2}" '
                                       f'pos="{c[0]} {sgn * c[1]} {pz}" quat="{quat}" {mass} {pad_contact} {robot_col}/>')
                            continue
                        out.append(f'<geom {tile} type="box" size="{tw / 2} {pt / 2} {tl / 2}" '
                                   f'pos="{px} {sgn * y} {pz}" {mass} {pad_contact} {robot_col}/>')
            out.append("</body>")
        out.append("</body>")

    body("base_link", base_link2world, 0)
    if part is not None:
        rho = part.mass / part.volume
        out.append(f'<body name="part" pos="0 0 {table_z + 0.5}"><freejoint name="part"/>')
        for i in range(len(part.hulls)):
            out.append(f'<geom name="part/{i}" type="mesh" mesh="part_{i}" density="{rho:.9g}" '
                       f'friction="{_f(cfg.part.friction)}" condim="{cfg.part.contact_dim}" contype="{PART}" conaffinity="{ENV | ROBOT}"/>')
        # the bore's wall as the robot meets it from the close on (session 20; switched by
        # PickSimulator.held_wall, with the hulls in part.table_only then off for the robot): no
        # mass (the mass and inertia are the hulls', as without them), never a table contact;
        # compiled with a contype of their own and no affinity: nothing collides with them until
        # the switch (contype and conaffinity both 0 would leave them out of the part's collision
        # tree for good: MuJoCo skips such visual-only geoms at compile time)
        for i in range(len(part.robot_only)):
            out.append(f'<geom name="part/r{i}" type="mesh" mesh="part_r{i}" density="0" '
                       f'friction="{_f(cfg.part.friction)}" condim="{cfg.part.contact_dim}" '
                       f'contype="{PART_ROBOT_ONLY}" conaffinity="0"/>')
        for i, (ctr, axes, half) in enumerate(part.robot_boxes):
            out.append(f'<geom name="part/b{i}" type="box" size="{_f(half)}" pos="{_f(ctr)}" quat="{_f(_quat(axes))}" '
                       f'density="0" friction="{_f(cfg.part.friction)}" condim="{cfg.part.contact_dim}" '
                       f'contype="{PART_ROBOT_ONLY}" conaffinity="0"/>')
        out.append("</body>")
    out.append("</worldbody>")
    out.append('<equality><joint joint1="finger1" joint2="finger2" polycoef="0 1 0 0 0"/></equality>')
    out.append("<actuator>")
    for k, j in enumerate(ARM_JOINTS):
        out.append(f'<position name="p_{j}" joint="{j}" kp="{rc.kp[k]}"/>')
        out.append(f'<velocity name="v_{j}" joint="{j}" kv="{rc.kv[k]}"/>')
    for name in FINGERS:
        out.append(f'<position name="{name}" joint="{name}" kp="{g.finger_kp}" forcerange="{-g.grip_force} {g.grip_force}"/>')
    out.append("</actuator>")
    out.append("</mujoco>")
    return "\n".join(out)


def _chord_tile(gripper, pt: float, x0: float, width: float) -> tuple[np.ndarray, float]:
    """One outer pad tile of a rounded finger as a box: its centre (x, y from the inner pad face
    out; (2,) [m]) and its turn about the finger's z [rad] (0 = the flat face), for the tile over
    ``x0`` .. ``x0 + width`` of the outer face. The box's outer face is the chord of the outer arc
    (``finger.outer_radius`` about its centre at y = thickness - radius) between those x, its
    depth ``pt`` under it; the box's half-width along the chord is ``width / 2 / cos(turn)``."""
    f = gripper.config.finger
    r = f.outer_radius
    cy = f.thickness - r
    a, b = (np.array([x, cy + math.sqrt(r * r - x * x)]) for x in (x0, x0 + width))
    ang = math.atan2(b[1] - a[1], b[0] - a[0])
    inward = np.array([math.sin(ang), -math.cos(ang)])  # the chord's normal towards the arc's centre
    return (a + b) / 2 + inward * pt / 2, ang


def build_cell_model(cfg: PhysicsConfig, gripper, table_z: float, part: PartSpec | None = None,
                     obstacles=()) -> CellModel:
    """Compile the cell (see :func:`build_xml`) and index its joints, actuators and geoms."""
    import mujoco

    xml = build_xml(cfg, gripper, table_z, part, obstacles)
    m = mujoco.MjModel.from_xml_string(xml)
    jid = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in ARM_JOINTS]
    fid = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in FINGERS]
    act = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, n)  # noqa: E731
    roles: dict[str, set] = {"table": set(), "obstacle": set(), "part": set(), "finger1": set(), "finger2": set(),
                             "gripper": set(), "arm": set(), "part_robot_only": set(), "part_table_only": set()}
    table_only = set(part.table_only) if part is not None else set()
    for i in range(m.ngeom):
        n = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, i) or ""
        if n == "table":
            roles["table"].add(i)
        elif n.startswith("obstacle/"):
            roles["obstacle"].add(i)
        elif n.startswith("part/"):
            roles["part"].add(i)
            if n.startswith(("part/r", "part/b")):
                roles["part_robot_only"].add(i)
            elif int(n[5:]) in table_only:
                roles["part_table_only"].add(i)
        elif n.startswith("robot/finger1"):
            roles["finger1"].add(i)
        elif n.startswith("robot/finger2"):
            roles["finger2"].add(i)
        elif n in ("robot/palm", "robot/flange"):
            roles["gripper"].add(i)
        elif n.startswith("robot/"):
            roles["arm"].add(i)
    pj = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "part") if part is not None else -1
    return CellModel(
        model=m, xml=xml, table_z=float(table_z),
        arm_qpos=np.array([m.jnt_qposadr[j] for j in jid]), arm_dof=np.array([m.jnt_dofadr[j] for j in jid]),
        finger_qpos=np.array([m.jnt_qposadr[j] for j in fid]),
        part_qpos=int(m.jnt_qposadr[pj]) if pj >= 0 else None, part_dof=int(m.jnt_dofadr[pj]) if pj >= 0 else None,
        arm_pos_act=np.array([act(f"p_{j}") for j in ARM_JOINTS]),
        arm_vel_act=np.array([act(f"v_{j}") for j in ARM_JOINTS]),
        finger_act=np.array([act(n) for n in FINGERS]),
        geoms=roles, tcp_site=mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tcp"),
        part_body=mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "part") if part is not None else -1,
        joint_lower=np.array([m.jnt_range[j][0] for j in jid]), joint_upper=np.array([m.jnt_range[j][1] for j in jid]),
        part=part)
