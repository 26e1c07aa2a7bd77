"""The MuJoCo scene of a standing humanoid, built from the same URDF as the kinematic model.

Construction (MjSpec directly, not dm_control.mjcf): MuJoCo's URDF importer reads the robot's
URDF (`RobotModel.source.clean_text`: meshes resolved, floating base joints removed) with static
bodies kept as bodies (`fusestatic="false"`), so every URDF link is a body of the same name.
The base body (the URDF's root) gets a free joint *inside the imported spec* and is placed at
`RobotModel.T_world_base`: the tree stays exactly the importer's, with no re-parenting of
bodies. The rest is added to the same spec from the robot's config: sites at the hand and spine
points and the sole centres, the floor, lights, a camera scaled to the robot's height,
visual-only goal sites, visual-only joint housings, a position actuator per movable joint and
the contact pairs. The compiled `MjModel` is handed to dm_control through
`dm_control.mujoco.Physics.from_model` (see `dyn_test.env`). dm_control.mjcf would need a round
trip through XML text and has no URDF importer of its own; MjSpec is MuJoCo's native
model-editing API and keeps one source of truth.

Contacts: the scene collides what the kinematic model judges, so that the transfer test
measures dynamics and not a second collision model.
- The feet touch the floor at the vertices of their sole polygons (`RobotModel.sole_polygons`,
  the support polygon the kinematic model judges the ZMP against), each a 1 mm sphere of sole
  friction; the feet's own geoms do not touch the floor. MuJoCo collides a mesh with a plane
  at a few of its vertices (four for a flat sole), which need not be the footprint's corners:
  Poppy's mesh soles stood on four points spanning a polygon up to 10 mm narrower than their
  footprint, and postures 11 mm inside the kinematic support polygon tipped over standing
  still. Every other robot geom collides with the floor (a fall).
- Self-contacts are generated for the kinematic model's checked pairs only (`RobotModel.pairs`,
  as explicit contact pairs of their links' geoms; MuJoCo collides meshes by their convex
  hulls, which lie inside the kinematic model's boxes). The pairs the model leaves out
  (neighbours, the config's ignored pairs, boxes touching when standing, links that never
  move against each other, such as the legs) get no contacts. For the G1 the meshes of some of
  them interpenetrate in postures the kinematic model calls valid (elbow and shoulder links in
  the torso by up to 24 mm: its config ignores those pairs, whose boxes overlap in a third to
  a half of all postures), and as contacts they pushed the arms aside at the first period and
  felled a robot standing still. So the scene follows the kinematic model, and
  `UncheckedOverlaps` reports where the meshes of its excluded pairs overlap (those with a
  link the policy moves), without acting on the simulation.

Actuators: one MuJoCo `position` actuator per movable joint, force-limited to the URDF effort
limit, with gains by the joint's role (held, shared by both arms, arm; `SceneConfig`):
kp = effort / saturation, kv = time_constant * kp, so the same settings serve robots of any
size (a servo reaches its effort limit at `saturation` rad of error).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field, replace

import mujoco
import numpy as np

from robot import RobotModel

FLOOR = "floor"
GOAL_SITES: tuple[str, str] = ("goal_left", "goal_right")
HAND_SITES: tuple[str, str] = ("hand_left", "hand_right")
SOLE_SITES: tuple[str, str] = ("sole_left", "sole_right")
SPINE_SITE = "spine_point"
CAMERA = "front"
ROOT_JOINT = "root"
#: Servo commands may exceed the joint limits by this much (rad): room for the controller's
#: velocity and gravity feedforward offsets (dyn_test.env); the targets themselves are clipped
#: to the limits, and the joint limits are enforced by MuJoCo either way.
CTRL_MARGIN = 0.5
#: Radius (m) of the sole contact points (see the module docstring).
SOLE_POINT_RADIUS = 0.001
# Contact bits (MuJoCo collides two geoms when contype1 & conaffinity2 or contype2 &
# conaffinity1): the floor meets the robot's geoms other than the feet's, and the sole
# points; no two robot geoms meet but through the explicit pairs (see the module docstring).
_BODY, _FLOOR = 1, 2


@dataclass(frozen=True)
class ServoClass:
    """Position-servo parameters of one actuator."""

    kp: float
    """Position gain, N m / rad."""
    kv: float
    """Velocity (damping) gain of the position actuator, N m s / rad."""
    armature: float
    """Reflected rotor inertia added to the joint, kg m^2."""
    damping: float
    """Passive joint damping, N m s / rad."""
    frictionloss: float
    """Dry joint friction, N m."""


@dataclass(frozen=True)
class ServoRole:
    """Servo settings of a joint role, scaled by each joint's effort limit."""

    saturation: float
    """Position error (rad) at which the servo reaches its effort limit: kp = effort / this."""
    time_constant: float
    """kv = time_constant * kp (s)."""
    armature: float
    """Reflected rotor inertia added to the joint, kg m^2."""
    damping: float
    """Passive joint damping, N m s / rad."""
    frictionloss: float
    """Dry joint friction, N m."""

    def servo(self, effort: float) -> ServoClass:
        kp = effort / self.saturation
        return ServoClass(kp, self.time_constant * kp, self.armature, self.damping,
                          self.frictionloss)


@dataclass(frozen=True)
class SceneConfig:
    """Physics and actuation settings of the scene (the servo roles may be overridden per
    robot by its config's `[servo]` table)."""

    timestep: float = 0.002
    """Physics timestep in s (at most 2 ms; the robot's control period must be a whole
    multiple)."""
    held_servo: ServoRole = ServoRole(saturation=0.015, time_constant=0.05, armature=0.01,
                                      damping=0.1, frictionloss=0.01)
    """Servo of the held joints (legs, head). They hold the standing pose and the legs carry
    the whole body, so they are stiff (a compliant stance tilts the robot onto its toes or
    heels and moves the CoP by centimetres) and well damped."""
    shared_servo: ServoRole = ServoRole(saturation=0.02, time_constant=0.02, armature=0.01,
                                        damping=0.1, frictionloss=0.01)
    """Servo of the controlled joints that move both hands (the torso: it carries the arms,
    chest and head)."""
    arm_servo: ServoRole = ServoRole(saturation=1 / 24, time_constant=1 / 60, armature=0.005,
                                     damping=0.05, frictionloss=0.005)
    """Servo of the controlled joints of one arm."""
    sole_friction: tuple[float, float, float] = (1.0, 0.01, 0.0001)
    """Sliding, torsional and rolling friction of the sole contact points (rubber soles)."""
    floor_friction: tuple[float, float, float] = (0.8, 0.005, 0.0001)
    """Friction of the floor (MuJoCo takes the larger of the two geoms' values)."""
    body_friction: tuple[float, float, float] = (0.5, 0.005, 0.0001)
    """Friction of the other robot geoms (self-contacts, falls)."""
    ground_solref: tuple[float, float] = (0.004, 1.0)
    """Contact time constant (s) and damping ratio of the floor and the sole points: a stiff floor
    (MuJoCo's default 0.02 s lets a loaded toe sink by millimetres and tilts the stance)."""
    ground_solimp: tuple[float, float, float, float, float] = (0.95, 0.99, 0.001, 0.5, 2.0)
    """Contact impedance of the floor and the sole points."""
    integrator: str = "implicitfast"
    """MuJoCo integrator: implicitfast treats actuator damping implicitly (stable at 2 ms)."""
    goal_rgba: tuple[tuple[float, ...], tuple[float, ...]] = ((0.9, 0.15, 0.15, 0.8),
                                                               (0.15, 0.35, 0.95, 0.8))
    """Colours of the left and right goal markers."""
    housing_rgba: tuple[float, float, float, float] = (0.25, 0.25, 0.28, 1.0)

    def __post_init__(self) -> None:
        if self.ground_solref[0] < 2 * self.timestep:
            raise ValueError("SceneConfig: ground_solref time constant must be at least twice "
                             f"the timestep ({2 * self.timestep} s)")
        if not 0 < self.timestep <= 0.002:
            raise ValueError(f"SceneConfig: timestep must be in (0, 0.002] s, got {self.timestep}")
        if self.integrator not in ("euler", "implicit", "implicitfast", "rk4"):
            raise ValueError(f"SceneConfig: unknown integrator {self.integrator!r}")

    def for_robot(self, robot: RobotModel) -> SceneConfig:
        """These settings with the robot config's `[servo]` overrides applied."""
        roles = {}
        for role, values in robot.config.servo.items():
            roles[f"{role}_servo"] = replace(getattr(self, f"{role}_servo"), **values)
        return replace(self, **roles)

    def n_substeps(self, robot: RobotModel) -> int:
        """Physics steps per control period of `robot`."""
        ratio = robot.control_dt / self.timestep
        if abs(ratio - round(ratio)) > 1e-9:
            raise ValueError(f"SceneConfig: the control period of {robot.name} "
                             f"({robot.control_dt} s) is not a whole multiple of timestep="
                             f"{self.timestep}")
        return int(round(ratio))

    def servo(self, robot: RobotModel, joint: str) -> ServoClass:
        """The servo of a movable joint of `robot`, by its role."""
        groups = robot.joint_groups
        if joint in groups["held"]:
            role = self.held_servo
        elif joint in groups["shared"]:
            role = self.shared_servo
        elif joint in robot.controlled:
            role = self.arm_servo
        else:
            raise KeyError(f"joint {joint!r} is not a movable joint of {robot.name}")
        effort = robot.effort[joint]
        if not effort > 0:
            raise ValueError(f"joint {joint!r} of {robot.name} has no effort limit (<limit "
                             "effort=...>): the servo needs one")
        return role.servo(effort)


def _quat_from_rotation(R: np.ndarray) -> list[float]:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=float).reshape(9))
    return q.tolist()


def _look_at_quat(eye: np.ndarray, target: np.ndarray) -> list[float]:
    """Camera orientation (MuJoCo cameras look along their -z, y up) from eye to target."""
    back = eye - target
    back /= np.linalg.norm(back)
    right = np.cross([0.0, 0.0, 1.0], back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    return _quat_from_rotation(np.stack([right, up, back], axis=1))


def robot_height(robot: RobotModel) -> float:
    """Height (m) of the highest collision-box corner in the standing pose."""
    poses = robot.link_poses()
    tops = [(poses[k][:3, :3] @ box.corners().T).T[:, 2].max() + poses[k][2, 3]
            for k, box in robot.boxes.items()]
    return float(max(tops))


def build_spec(robot: RobotModel, config: SceneConfig | None = None,
               pairs: list[tuple[str, str]] | None = None) -> mujoco.MjSpec:
    """The scene of `robot` as an editable MjSpec (see the module docstring); `pairs`: the link
    pairs given self-contacts (default: the checked pairs, `robot.pairs`)."""
    cfg = (config or SceneConfig()).for_robot(robot)
    cfg.n_substeps(robot)  # the control period must be a whole number of physics steps
    text = robot.source.clean_text(
        mujoco='<compiler fusestatic="false" discardvisual="true" strippath="false"/>')
    spec = mujoco.MjSpec.from_string(text)
    spec.modelname = f"{robot.name}_scene"
    # The URDF importer sets discardvisual (it imported only the collision shapes); keep the
    # visual-only elements added below (floor texture, skybox, joint housings).
    spec.compiler.discardvisual = False
    spec.option.timestep = cfg.timestep
    spec.option.integrator = getattr(mujoco.mjtIntegrator, f"mjINT_{cfg.integrator.upper()}")
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.visual.global_.offwidth = 1280
    spec.visual.global_.offheight = 960

    # Free-floating base at its standing pose (see module docstring).
    base = spec.body(robot.base_link)
    base.add_freejoint(name=ROOT_JOINT)
    T = robot.T_world_base
    base.pos = T[:3, 3].tolist()
    base.quat = _quat_from_rotation(T[:3, :3])

    # Name every imported (collision) geom after its body; set frictions and contact bits (a
    # foot's own geoms do not meet the floor: its sole points do).
    feet = set(robot.feet)
    collision_geoms: dict[str, list[str]] = {}
    for body in spec.bodies:
        for k, geom in enumerate(body.geoms):
            geom.name = body.name if k == 0 else f"{body.name}_{k}"
            geom.friction = list(cfg.body_friction)
            geom.condim = 3
            geom.contype, geom.conaffinity = _BODY, 0 if body.name in feet else _FLOOR
            collision_geoms.setdefault(body.name, []).append(geom.name)

    # Visual-only housings for the links that have a visual sphere but no collision shape.
    for name, link in robot.urdf.link_map.items():
        if link.collisions or not link.visuals:
            continue
        sphere = link.visuals[0].geometry.sphere
        if sphere is None:
            continue
        spec.body(name).add_geom(name=f"{name}_visual", type=mujoco.mjtGeom.mjGEOM_SPHERE,
                                 size=[sphere.radius, 0, 0], contype=0, conaffinity=0, group=1,
                                 rgba=list(cfg.housing_rgba), mass=0.0, density=0.0)

    # Sites at the hand and spine points and at the sole centres.
    marker = dict(size=[0.008, 0, 0], rgba=[1.0, 0.8, 0.1, 1.0], group=3)
    for name, point in ((HAND_SITES[0], robot.hands[0]), (HAND_SITES[1], robot.hands[1]),
                        (SPINE_SITE, robot.spine)):
        spec.body(point.link).add_site(name=name, pos=list(point.offset), **marker)
    standing = robot.link_poses()
    for name, foot, centre in zip(SOLE_SITES, robot.feet, robot.sole_centres, strict=True):
        T_foot_world = np.linalg.inv(standing[foot])
        spec.body(foot).add_site(name=name, pos=(T_foot_world @ np.append(centre, 1))[:3].tolist(),
                                 quat=_quat_from_rotation(T_foot_world[:3, :3]), **marker)

    # The sole contact points, in each foot's frame: r above the sole polygon's vertices.
    for foot, polygon in zip(robot.feet, robot.sole_polygons, strict=True):
        T_foot_world = np.linalg.inv(standing[foot])
        for k, (x, y) in enumerate(polygon):
            centre = (T_foot_world @ np.array([x, y, SOLE_POINT_RADIUS, 1.0]))[:3]
            spec.body(foot).add_geom(
                name=f"{foot}_sole_{k}", type=mujoco.mjtGeom.mjGEOM_SPHERE,
                size=[SOLE_POINT_RADIUS, 0, 0], pos=centre.tolist(), contype=0,
                conaffinity=_FLOOR, condim=3, friction=list(cfg.sole_friction),
                solref=list(cfg.ground_solref), solimp=list(cfg.ground_solimp), mass=0.0,
                density=0.0, group=3)

    # Joints and position actuators (every movable joint).
    for name in robot.movable:
        servo = cfg.servo(robot, name)
        joint = spec.joint(name)
        joint.armature = servo.armature
        joint.damping = [servo.damping, 0.0, 0.0]  # MuJoCo 4: polynomial coefficients
        joint.frictionloss = servo.frictionloss
        j = robot.joints[name]
        effort = robot.effort[name]
        act = spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=servo.kp, kv=servo.kv)
        act.ctrllimited = True  # targets stay within the limits; the controller's feedforward
        act.ctrlrange = [j.lower - CTRL_MARGIN, j.upper + CTRL_MARGIN]  # terms may go beyond
        act.forcelimited = True
        act.forcerange = [-effort, effort]

    # Floor, light, camera, goal markers (sizes follow the robot's height).
    H = robot_height(robot)
    world = spec.worldbody
    spec.add_texture(name="grid", type=mujoco.mjtTexture.mjTEXTURE_2D,
                     builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER, width=256, height=256,
                     rgb1=[0.82, 0.84, 0.86], rgb2=[0.7, 0.72, 0.75])
    spec.add_texture(name="sky", type=mujoco.mjtTexture.mjTEXTURE_SKYBOX,
                     builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT, width=128, height=128,
                     rgb1=[0.92, 0.94, 0.97], rgb2=[0.55, 0.62, 0.72])
    spec.add_material(name="grid", texrepeat=[8, 8],
                      textures=["", "grid", "", "", "", "", "", "", "", ""])
    world.add_geom(name=FLOOR, type=mujoco.mjtGeom.mjGEOM_PLANE,
                   size=[max(2.0, 3 * H), max(2.0, 3 * H), 0.05],
                   friction=list(cfg.floor_friction), material="grid", condim=3,
                   contype=_FLOOR, conaffinity=0, solref=list(cfg.ground_solref),
                   solimp=list(cfg.ground_solimp))
    world.add_light(name="key", pos=[0.7 * H, -0.95 * H, 2.4 * H], dir=[-0.3, 0.4, -1.0],
                    diffuse=[0.8] * 3, castshadow=True)
    world.add_light(name="fill", pos=[-1.2 * H, 1.2 * H, 1.8 * H], dir=[0.5, -0.5, -1.0],
                    diffuse=[0.3] * 3, castshadow=False)
    eye, target = np.array([1.4, -1.13, 0.82]) * H, np.array([0.0, 0.0, 0.5]) * H
    world.add_camera(name=CAMERA, pos=eye.tolist(), quat=_look_at_quat(eye, target), fovy=45.0)
    for name, rgba in zip(GOAL_SITES, cfg.goal_rgba, strict=True):
        world.add_site(name=name, pos=[0.0, 0.0, -1.0], size=[0.014 * H, 0, 0],
                       type=mujoco.mjtGeom.mjGEOM_SPHERE, rgba=list(rgba), group=2)

    # Self-contacts: the checked pairs' geoms, pair by pair (MuJoCo's default contact
    # parameters, the robot's friction: sliding, torsional, rolling twice).
    sliding, torsional, rolling = cfg.body_friction
    for a, b in robot.pairs if pairs is None else pairs:
        if a not in collision_geoms or b not in collision_geoms:
            raise ValueError(f"checked pair ({a}, {b}) of {robot.name}: a link without "
                             "collision geometry in the MuJoCo scene")
        for g1, g2 in itertools.product(collision_geoms[a], collision_geoms[b]):
            spec.add_pair(geomname1=g1, geomname2=g2, condim=3,
                          friction=[sliding, sliding, torsional, rolling, rolling])
    return spec


def set_standing(model: mujoco.MjModel, data: mujoco.MjData, robot: RobotModel,
                 q: np.ndarray | None = None) -> None:
    """Base at its standing pose, every joint at the robot's standing pose (the controlled
    joints at `q (n,)` when given), zero velocity, actuator targets equal to the joint
    angles."""
    idx = SceneIndex(model, robot)
    data.qpos[:] = model.qpos0
    T = robot.T_world_base
    data.qpos[idx.root_qpos:idx.root_qpos + 3] = T[:3, 3]
    data.qpos[idx.root_qpos + 3:idx.root_qpos + 7] = _quat_from_rotation(T[:3, :3])
    q_all = np.array([robot.standing[n] for n in robot.movable])
    if q is not None:
        q_all[idx.upper_in_all] = q
    data.qpos[idx.joint_qpos] = q_all
    data.qvel[:] = 0.0
    data.ctrl[idx.actuators] = q_all
    data.act[:] = 0.0 if model.na else data.act


@dataclass
class SceneIndex:
    """Addresses into MjModel/MjData of the things the env and metrics read."""

    model: mujoco.MjModel
    robot: RobotModel
    root_qpos: int = field(init=False)
    joint_qpos: np.ndarray = field(init=False)  # (J,) qpos address per robot.movable joint
    joint_dof: np.ndarray = field(init=False)  # (J,) dof address
    actuators: np.ndarray = field(init=False)  # (J,) actuator id per robot.movable joint
    upper_in_all: np.ndarray = field(init=False)  # (n,) index of the controlled joints in J
    hand_sites: np.ndarray = field(init=False)  # (2,) left, right
    spine_site: int = field(init=False)
    sole_sites: np.ndarray = field(init=False)  # (2,) left, right
    goal_sites: np.ndarray = field(init=False)  # (2,) left, right
    base_body: int = field(init=False)
    foot_bodies: np.ndarray = field(init=False)  # (2,) left, right
    sole_local: list[np.ndarray] = field(init=False)  # per foot: sole polygon (V, 3), body frame
    floor_geom: int = field(init=False)
    foot_geoms: np.ndarray = field(init=False)  # geoms of the two foot bodies
    robot_geoms: np.ndarray = field(init=False)  # every colliding robot geom

    def __post_init__(self) -> None:
        m, robot = self.model, self.robot

        def oid(kind, name: str) -> int:
            i = mujoco.mj_name2id(m, kind, name)
            if i < 0:
                raise KeyError(f"scene has no {kind.name[6:].lower()} named {name!r}")
            return i

        J, A, S, B, G = (mujoco.mjtObj.mjOBJ_JOINT, mujoco.mjtObj.mjOBJ_ACTUATOR,
                         mujoco.mjtObj.mjOBJ_SITE, mujoco.mjtObj.mjOBJ_BODY,
                         mujoco.mjtObj.mjOBJ_GEOM)
        self.root_qpos = int(m.jnt_qposadr[oid(J, ROOT_JOINT)])
        jids = [oid(J, n) for n in robot.movable]
        self.joint_qpos = np.array([m.jnt_qposadr[j] for j in jids])
        self.joint_dof = np.array([m.jnt_dofadr[j] for j in jids])
        self.actuators = np.array([oid(A, n) for n in robot.movable])
        self.upper_in_all = np.array([robot.movable.index(n) for n in robot.controlled])
        self.hand_sites = np.array([oid(S, n) for n in HAND_SITES])
        self.spine_site = oid(S, SPINE_SITE)
        self.sole_sites = np.array([oid(S, n) for n in SOLE_SITES])
        self.goal_sites = np.array([oid(S, n) for n in GOAL_SITES])
        self.base_body = oid(B, robot.base_link)
        self.foot_bodies = np.array([oid(B, n) for n in robot.feet])
        standing = robot.link_poses()
        self.sole_local = []
        for foot, poly in zip(robot.feet, robot.sole_polygons, strict=True):
            pts = np.c_[poly, np.zeros(len(poly)), np.ones(len(poly))]
            self.sole_local.append((np.linalg.inv(standing[foot]) @ pts.T).T[:, :3])
        self.floor_geom = oid(G, FLOOR)
        feet = set(self.foot_bodies.tolist())
        colliding = [g for g in range(m.ngeom)
                     if g != self.floor_geom and (m.geom_contype[g] or m.geom_conaffinity[g])]
        self.robot_geoms = np.array(colliding)
        self.foot_geoms = np.array([g for g in colliding if m.geom_bodyid[g] in feet])


@dataclass
class Scene:
    """A robot's compiled scene: the robot, the settings, the MjModel and its addresses."""

    robot: RobotModel
    config: SceneConfig
    model: mujoco.MjModel
    index: SceneIndex

    @classmethod
    def build(cls, robot: RobotModel, config: SceneConfig | None = None) -> Scene:
        cfg = (config or SceneConfig()).for_robot(robot)
        model = build_model(robot, cfg)
        return cls(robot, cfg, model, SceneIndex(model, robot))

    @property
    def n_substeps(self) -> int:
        return self.config.n_substeps(self.robot)


def build_model(robot: RobotModel, config: SceneConfig | None = None) -> mujoco.MjModel:
    """Compile the scene of `robot`; the keyframe `standing` holds the standing pose."""
    spec = build_spec(robot, config)
    model = spec.compile()
    data = mujoco.MjData(model)
    set_standing(model, data, robot)
    spec.add_key(name="standing", qpos=data.qpos.tolist(), ctrl=data.ctrl.tolist())
    return spec.compile()


def unchecked_pairs(robot: RobotModel) -> list[tuple[str, str]]:
    """The link pairs the kinematic model excludes other than as neighbours (its config's
    ignored pairs, boxes touching when standing, pairs it finds out of reach:
    `RobotModel.excluded_pairs`) whose meshes are apart in the standing pose. The scene makes
    no contacts for them; `UncheckedOverlaps` reports where they overlap."""
    candidates = sorted(p for p, why in robot.excluded_pairs.items() if why != "adjacent")
    model = build_spec(robot, pairs=candidates).compile()
    data = mujoco.MjData(model)
    set_standing(model, data, robot)
    mujoco.mj_forward(model, data)
    touching = set(_overlapping_pairs(model, data, 0.0))
    return [p for p in candidates if p not in touching]


def _overlapping_pairs(model: mujoco.MjModel, data: mujoco.MjData, below: float
                       ) -> list[tuple[str, str]]:
    """Body pairs (sorted names) of the current contacts with distance below `below` (m)."""
    out = set()
    for c in data.contact[:data.ncon]:
        if c.dist < below:
            out.add(tuple(sorted(model.body(model.geom_bodyid[g]).name
                                 for g in (c.geom1, c.geom2))))
    return sorted(out)


class UncheckedOverlaps:
    """Where the meshes of `unchecked_pairs` overlap, without touching the simulation: a second
    model of the same robot whose only contacts are those pairs, fed the simulation's
    configuration (collision detection only, about a millisecond a call)."""

    def __init__(self, robot: RobotModel):
        self.pairs = unchecked_pairs(robot)
        self.model = build_spec(robot, pairs=self.pairs).compile()
        self.model.geom_contype[:] = 0  # the explicit pairs only (no floor, no sole points)
        self.model.geom_conaffinity[:] = 0
        self.data = mujoco.MjData(self.model)

    def __call__(self, qpos: np.ndarray) -> tuple[float, list[tuple[str, str]]]:
        """(deepest penetration, m, 0 if none; the overlapping pairs) at `qpos` (the scene's)."""
        if not self.pairs:
            return 0.0, []
        self.data.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_collision(self.model, self.data)
        dist = self.data.contact.dist[:self.data.ncon]
        depth = float(-dist.min()) if len(dist) and dist.min() < 0 else 0.0
        return depth, _overlapping_pairs(self.model, self.data, 0.0) if depth > 0 else []


def robot_body_pairs(model: mujoco.MjModel) -> list[tuple[str, str]]:
    """Body pairs (sorted names) for which the compiled model generates self-contacts: its
    explicit pairs (no two robot geoms meet otherwise)."""
    return sorted({tuple(sorted(model.body(model.geom_bodyid[g]).name for g in (g1, g2)))
                   for g1, g2 in zip(model.pair_geom1, model.pair_geom2, strict=True)})
