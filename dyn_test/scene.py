"""The MuJoCo scene of the standing humanoid, built from the same URDF as the kinematic model.

Construction (MjSpec directly, not dm_control.mjcf): `mujoco.MjSpec.from_file` imports
`robot/humanoid27.urdf`. MuJoCo's URDF importer keeps the root link (`pelvis`) as a body
without a joint, which `compile()` then fuses into the world body (fusestatic), so the robot
would be bolted to the ground. We give that body a free joint *inside the imported spec*
(`spec.body("pelvis").add_freejoint()`) and place it at `robot.BASE_POSITION_STANDING`: the
tree stays exactly the importer's, with no XML rewriting and no re-parenting of bodies. The
rest is added to the same spec: sites at the URDF's massless frames (hands, spine top, soles,
head top; the importer keeps them only as anonymous `<frame>`s, so their offsets are read from
the URDF's fixed joints with yourdfpy), the floor, lights, a camera, visual-only goal sites,
visual-only joint housings, the 27 position actuators and the contact filter. The compiled
`MjModel` is handed to dm_control through `dm_control.mujoco.Physics.from_model` (see
`dyn_test.env`). dm_control.mjcf would need a round trip through XML text and has no URDF
importer of its own; MjSpec is MuJoCo's native model-editing API and keeps one source of truth.

Contacts: every robot geom collides with the floor. Self-contacts are generated between every
pair of robot geoms except (a) geometric neighbours: the nearest ancestors that carry geometry,
across the massless-shape joint housings (the same rule as the kinematic model's collision
boxes), and (b) pairs already touching in the standing pose. Which of the generated
self-contacts *count* as a self-collision is decided by `dyn_test.contacts` from the kinematic
model's checked pairs.

Actuators: one MuJoCo `position` actuator per joint (all 27), force-limited to the URDF effort
limit. Gains and servo parameters are per joint group (legs, torso, arms, head), see
`SceneConfig`.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import mujoco
import numpy as np

import robot

FLOOR = "floor"
GOAL_SITES: tuple[str, str] = ("goal_left", "goal_right")
CAMERA = "front"
ROOT_JOINT = "root"
#: Servo commands may exceed the joint limits by this much (rad): room for the controller's
#: velocity and gravity feedforward offsets (dyn_test.env); the targets themselves are clipped
#: to the limits, and the joint limits are enforced by MuJoCo either way.
CTRL_MARGIN = 0.5


@dataclass(frozen=True)
class ServoClass:
    """Position-servo parameters of one actuator class (one URDF effort limit)."""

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
class SceneConfig:
    """Physics and actuation settings of the scene."""

    timestep: float = 0.002
    """Physics timestep in s (at most 2 ms; robot.CONTROL_DT must be a whole multiple)."""
    leg_servo: ServoClass = ServoClass(kp=400.0, kv=20.0, armature=0.01, damping=0.1,
                                       frictionloss=0.01)
    """Servo of the 12 leg joints. They hold the standing pose and carry the whole body, so
    they are stiff (a compliant stance tilts the robot onto its toes or heels and moves the
    CoP by centimetres) and damped far more than the light upper-body links."""
    torso_servo: ServoClass = ServoClass(kp=300.0, kv=6.0, armature=0.01, damping=0.1,
                                         frictionloss=0.01)
    """Servo of the 5 torso joints (they carry the arms, chest and head)."""
    arm_servo: ServoClass = ServoClass(kp=60.0, kv=1.0, armature=0.005, damping=0.05,
                                       frictionloss=0.005)
    """Servo of the 8 arm joints."""
    head_servo: ServoClass = ServoClass(kp=60.0, kv=1.0, armature=0.005, damping=0.05,
                                        frictionloss=0.005)
    """Servo of the 2 head joints (they hold the standing pose)."""
    sole_friction: tuple[float, float, float] = (1.0, 0.01, 0.0001)
    """Sliding, torsional and rolling friction of the foot geoms (rubber soles)."""
    floor_friction: tuple[float, float, float] = (0.8, 0.005, 0.0001)
    """Friction of the floor (MuJoCo takes the larger of the two geoms' values)."""
    body_friction: tuple[float, float, float] = (0.5, 0.005, 0.0001)
    """Friction of the other robot geoms (self-contacts, falls)."""
    ground_solref: tuple[float, float] = (0.004, 1.0)
    """Contact time constant (s) and damping ratio of the floor and the soles: a stiff floor
    (MuJoCo's default 0.02 s lets a loaded toe sink by millimetres and tilts the stance)."""
    ground_solimp: tuple[float, float, float, float, float] = (0.95, 0.99, 0.001, 0.5, 2.0)
    """Contact impedance of the floor and the soles."""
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
        ratio = robot.CONTROL_DT / self.timestep
        if abs(ratio - round(ratio)) > 1e-9:
            raise ValueError(f"SceneConfig: robot.CONTROL_DT={robot.CONTROL_DT} is not a whole "
                             f"multiple of timestep={self.timestep}")
        if self.integrator not in ("euler", "implicit", "implicitfast", "rk4"):
            raise ValueError(f"SceneConfig: unknown integrator {self.integrator!r}")

    @property
    def n_substeps(self) -> int:
        return int(round(robot.CONTROL_DT / self.timestep))

    def servo(self, joint: str) -> ServoClass:
        """The servo settings of a joint, by its group in robot/ (legs, torso, arms, head)."""
        if joint in robot.LEG_JOINTS:
            return self.leg_servo
        if joint in robot.TORSO_JOINTS:
            return self.torso_servo
        if joint in robot.HEAD_JOINTS:
            return self.head_servo
        if joint in robot.LEFT_ARM_JOINTS + robot.RIGHT_ARM_JOINTS:
            return self.arm_servo
        raise KeyError(f"joint {joint!r} is in no joint group of robot/")


def fixed_frames() -> dict[str, tuple[str, np.ndarray]]:
    """Massless URDF frames: `{frame: (parent link, T_parent_frame (4, 4))}`."""
    urdf = robot.load_urdf()
    return {j.child: (j.parent, np.asarray(j.origin, dtype=float))
            for j in urdf.joint_map.values() if j.type == "fixed"}


def _geometric_parents() -> dict[str, str | None]:
    """For each link with collision geometry, its nearest ancestor that also has some."""
    urdf = robot.load_urdf()
    parent = {j.child: j.parent for j in urdf.joint_map.values()}
    shaped = {n for n, link in urdf.link_map.items() if link.collisions}
    out: dict[str, str | None] = {}
    for name in shaped:
        p = parent.get(name)
        while p is not None and p not in shaped:
            p = parent.get(p)
        out[name] = p
    return out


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


def _standing_touch_pairs(spec: mujoco.MjSpec) -> set[tuple[str, str]]:
    """Body pairs whose geoms touch in the standing pose (given the current exclusions)."""
    model = spec.compile()
    data = mujoco.MjData(model)
    set_standing(model, data)
    mujoco.mj_forward(model, data)
    floor = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, FLOOR)
    out = set()
    for c in data.contact[: data.ncon]:
        if floor in (c.geom1, c.geom2):
            continue
        b1, b2 = (model.body(model.geom_bodyid[g]).name for g in (c.geom1, c.geom2))
        out.add(tuple(sorted((b1, b2))))
    return out


def build_spec(config: SceneConfig | None = None) -> mujoco.MjSpec:
    """The scene as an editable MjSpec (see the module docstring)."""
    cfg = config or SceneConfig()
    spec = mujoco.MjSpec.from_file(str(robot.URDF_PATH))
    spec.modelname = "humanoid27_scene"
    # The URDF importer sets discardvisual (it imported only the collision shapes); keep the
    # visual-only elements added below (floor texture, skybox, joint housings).
    spec.compiler.discardvisual = False
    spec.option.timestep = cfg.timestep
    spec.option.integrator = getattr(mujoco.mjtIntegrator, f"mjINT_{cfg.integrator.upper()}")
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.visual.global_.offwidth = 1280
    spec.visual.global_.offheight = 960

    # Free-floating base at its standing pose (see module docstring).
    pelvis = spec.body(robot.BASE_LINK)
    pelvis.add_freejoint(name=ROOT_JOINT)
    pelvis.pos = list(robot.BASE_POSITION_STANDING)
    pelvis.quat = [1.0, 0.0, 0.0, 0.0]

    # Name every imported (collision) geom after its body; set frictions.
    feet = set(robot.FOOT_FRAMES)
    for body in spec.bodies:
        for k, geom in enumerate(body.geoms):
            geom.name = body.name if k == 0 else f"{body.name}_{k}"
            geom.friction = list(cfg.sole_friction if body.name in feet else cfg.body_friction)
            if body.name in feet:
                geom.solref, geom.solimp = list(cfg.ground_solref), list(cfg.ground_solimp)
            geom.condim = 3
            geom.contype, geom.conaffinity = 1, 1

    # Visual-only housings for the links that have a visual but no collision shape.
    urdf = robot.load_urdf()
    for name, link in urdf.link_map.items():
        if link.collisions or not link.visuals:
            continue
        sphere = link.visuals[0].geometry.sphere
        if sphere is None:
            continue
        spec.body(name).add_geom(name=f"{name}_visual", type=mujoco.mjtGeom.mjGEOM_SPHERE,
                                 size=[sphere.radius, 0, 0], contype=0, conaffinity=0, group=1,
                                 rgba=list(cfg.housing_rgba), mass=0.0, density=0.0)

    # Sites at the massless URDF frames (hands, spine top, soles, head top).
    for frame, (parent, T) in fixed_frames().items():
        spec.body(parent).add_site(name=frame, pos=T[:3, 3].tolist(),
                                   quat=_quat_from_rotation(T[:3, :3]),
                                   size=[0.008, 0, 0], rgba=[1.0, 0.8, 0.1, 1.0], group=3)

    # Joints and position actuators (all 27).
    for name in robot.ALL_JOINTS:
        servo = cfg.servo(name)
        joint = spec.joint(name)
        joint.armature = servo.armature
        joint.damping = [servo.damping, 0.0, 0.0]  # MuJoCo 4: polynomial coefficients
        joint.frictionloss = servo.frictionloss
        lo, hi = robot.JOINT_LIMITS[name]
        effort = robot.EFFORT_LIMITS[name]
        act = spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=servo.kp, kv=servo.kv)
        act.ctrllimited = True  # targets stay within the limits; the controller's feedforward
        act.ctrlrange = [lo - CTRL_MARGIN, hi + CTRL_MARGIN]  # terms may reach a bit beyond
        act.forcelimited = True
        act.forcerange = [-effort, effort]

    # Floor, light, camera, goal markers.
    world = spec.worldbody
    spec.add_texture(name="grid", type=mujoco.mjtTexture.mjTEXTURE_2D,
                     builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER, width=256, height=256,
                     rgb1=[0.82, 0.84, 0.86], rgb2=[0.7, 0.72, 0.75])
    spec.add_texture(name="sky", type=mujoco.mjtTexture.mjTEXTURE_SKYBOX,
                     builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT, width=128, height=128,
                     rgb1=[0.92, 0.94, 0.97], rgb2=[0.55, 0.62, 0.72])
    spec.add_material(name="grid", texrepeat=[8, 8],
                      textures=["", "grid", "", "", "", "", "", "", "", ""])
    world.add_geom(name=FLOOR, type=mujoco.mjtGeom.mjGEOM_PLANE, size=[2.0, 2.0, 0.05],
                   friction=list(cfg.floor_friction), material="grid", condim=3,
                   contype=1, conaffinity=1, solref=list(cfg.ground_solref),
                   solimp=list(cfg.ground_solimp))
    world.add_light(name="key", pos=[0.6, -0.8, 2.0], dir=[-0.3, 0.4, -1.0], diffuse=[0.8] * 3,
                    castshadow=True)
    world.add_light(name="fill", pos=[-1.0, 1.0, 1.5], dir=[0.5, -0.5, -1.0], diffuse=[0.3] * 3,
                    castshadow=False)
    eye, target = np.array([1.05, -0.85, 0.62]), np.array([0.0, 0.0, 0.36])
    world.add_camera(name=CAMERA, pos=eye.tolist(), quat=_look_at_quat(eye, target), fovy=45.0)
    for name, rgba in zip(GOAL_SITES, cfg.goal_rgba, strict=True):
        world.add_site(name=name, pos=[0.0, 0.0, -1.0], size=[0.012, 0, 0],
                       type=mujoco.mjtGeom.mjGEOM_SPHERE, rgba=list(rgba), group=2)

    # Self-contact filter: exclude geometric neighbours, then pairs touching when standing.
    for child, parent in _geometric_parents().items():
        if parent is not None:
            spec.add_exclude(bodyname1=parent, bodyname2=child)
    for b1, b2 in sorted(_standing_touch_pairs(spec)):
        spec.add_exclude(bodyname1=b1, bodyname2=b2)
    return spec


def set_standing(model: mujoco.MjModel, data: mujoco.MjData,
                 q_upper: np.ndarray | None = None) -> None:
    """Base at its standing pose, all joints at robot.STANDING_POSE (the upper body at
    `q_upper (13,)` when given), zero velocity, actuator targets equal to the joint angles."""
    idx = SceneIndex(model)
    data.qpos[:] = model.qpos0
    data.qpos[idx.root_qpos:idx.root_qpos + 7] = [*robot.BASE_POSITION_STANDING, 1, 0, 0, 0]
    q_all = np.array([robot.STANDING_POSE[n] for n in robot.ALL_JOINTS])
    if q_upper is not None:
        q_all[idx.upper_in_all] = q_upper
    data.qpos[idx.joint_qpos] = q_all
    data.qvel[:] = 0.0
    data.ctrl[idx.actuators] = q_all
    data.act[:] = 0.0 if model.na else data.act


@dataclass
class SceneIndex:
    """Addresses into MjModel/MjData of the things the env and metrics read."""

    model: mujoco.MjModel
    root_qpos: int = field(init=False)
    joint_qpos: np.ndarray = field(init=False)  # (27,) qpos address per robot.ALL_JOINTS
    joint_dof: np.ndarray = field(init=False)  # (27,) dof address
    actuators: np.ndarray = field(init=False)  # (27,) actuator id per robot.ALL_JOINTS
    upper_in_all: np.ndarray = field(init=False)  # (13,) index of UPPER_BODY_JOINTS in ALL
    hand_sites: np.ndarray = field(init=False)  # (2,) left, right
    spine_site: int = field(init=False)
    sole_sites: np.ndarray = field(init=False)  # (2,) left, right
    goal_sites: np.ndarray = field(init=False)  # (2,) left, right
    base_body: int = field(init=False)
    floor_geom: int = field(init=False)
    foot_geoms: np.ndarray = field(init=False)  # geoms of the two foot bodies
    robot_geoms: np.ndarray = field(init=False)  # every colliding robot geom

    def __post_init__(self) -> None:
        m = self.model

        def oid(kind, name: str) -> int:
            i = mujoco.mj_name2id(m, kind, name)
            if i < 0:
                raise KeyError(f"scene has no {kind.name[6:].lower()} named {name!r}")
            return i

        J, A, S, B, G = (mujoco.mjtObj.mjOBJ_JOINT, mujoco.mjtObj.mjOBJ_ACTUATOR,
                         mujoco.mjtObj.mjOBJ_SITE, mujoco.mjtObj.mjOBJ_BODY,
                         mujoco.mjtObj.mjOBJ_GEOM)
        self.root_qpos = int(m.jnt_qposadr[oid(J, ROOT_JOINT)])
        jids = [oid(J, n) for n in robot.ALL_JOINTS]
        self.joint_qpos = np.array([m.jnt_qposadr[j] for j in jids])
        self.joint_dof = np.array([m.jnt_dofadr[j] for j in jids])
        self.actuators = np.array([oid(A, n) for n in robot.ALL_JOINTS])
        self.upper_in_all = np.array([robot.ALL_JOINTS.index(n) for n in robot.UPPER_BODY_JOINTS])
        self.hand_sites = np.array([oid(S, n) for n in robot.HAND_FRAMES])
        self.spine_site = oid(S, robot.SPINE_TOP_FRAME)
        self.sole_sites = np.array([oid(S, n) for n in robot.SOLE_FRAMES])
        self.goal_sites = np.array([oid(S, n) for n in GOAL_SITES])
        self.base_body = oid(B, robot.BASE_LINK)
        self.floor_geom = oid(G, FLOOR)
        feet = {oid(B, n) for n in robot.FOOT_FRAMES}
        colliding = [g for g in range(m.ngeom)
                     if g != self.floor_geom and (m.geom_contype[g] or m.geom_conaffinity[g])]
        self.robot_geoms = np.array(colliding)
        self.foot_geoms = np.array([g for g in colliding if m.geom_bodyid[g] in feet])


def build_model(config: SceneConfig | None = None) -> mujoco.MjModel:
    """Compile the scene; the keyframe `standing` holds the standing pose."""
    spec = build_spec(config)
    model = spec.compile()
    data = mujoco.MjData(model)
    set_standing(model, data)
    spec.add_key(name="standing", qpos=data.qpos.tolist(), ctrl=data.ctrl.tolist())
    return spec.compile()


def robot_body_pairs(model: mujoco.MjModel) -> list[tuple[str, str]]:
    """Body pairs (sorted names) for which the compiled model generates self-contacts."""
    excluded = {tuple(sorted((model.body(int(s) >> 16).name, model.body(int(s) & 0xFFFF).name)))
                for s in model.exclude_signature}
    idx = SceneIndex(model)
    bodies = sorted({model.body(model.geom_bodyid[g]).name for g in idx.robot_geoms})
    parent = {model.body(b).name: model.body(model.body_parentid[b]).name
              for b in range(1, model.nbody)}
    return [(a, b) for a, b in itertools.combinations(bodies, 2)
            if (a, b) not in excluded and parent.get(a) != b and parent.get(b) != a]
