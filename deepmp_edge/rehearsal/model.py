"""The MuJoCo scene of a rehearsal: table, the phantom from the depth image, the Panda and its controller.

* Table: a plane at the scene's table height.
* Phantom: a MuJoCo height field sampled from :meth:`deepmp_edge.safety.Scene.surface_height`
  on the scene's own 3 mm raster (optionally raised by a skin offset where the phantom is).
* Panda: example-robot-data's URDF (located by :func:`deepmp_edge.core.robot.panda_files`) with
  its collision STLs and boxes, fingers locked closed (as :func:`deepmp_edge.core.robot.load_panda`
  does), every link gravity-compensated through its actuator (so compensation counts against
  the torque limits), a position-and-velocity joint impedance actuator per joint, no
  self-collision.
* Tactile patch: a sphere of 10 mm radius on the left finger, its tip at the contact point
  (:data:`deepmp_edge.core.robot.TACTILE_OFFSET`), carried by a slide joint along the finger axis
  whose spring is the silicone under the patch.

Why the compliance sits in the patch and not in the height field's solref/solimp: MuJoCo
collides a geom with a height field prism by prism, one contact per prism up to 50 per geom
pair, and each soft contact is a spring of its own. Measured here on a 3 mm field, a 10 mm
sphere 1 mm deep makes 18-30 contacts whose summed depth is twice the displaced volume, and
from 4 mm on the count saturates at 50, so a soft height field gives a force that depends on
the grid and the contact count, not on the silicone. The skin's compliance is therefore a
linear spring K (:func:`deepmp_edge.rehearsal.config.patch_stiffness`, N/m) with damping
K * ``damping_time`` in series with a stiff contact (solref timeconst 5 ms for the 50 g patch,
2 ms for every other link; solimp 0.95-0.99): the net contact force is K times the indentation
whatever the number of contacts, the phantom keeps the exact raster geometry for every other
link, and a skin offset or a stiffness factor changes the scene, not the solver. Beyond
``max_compression`` the skin bottoms out.

The controller the robot runs (what a plan file's safety config records)
------------------------------------------------------------------------
*Free mode* (everywhere but near the skin): joint impedance with the gains of franka_ros'
``joint_impedance_example_controller``, tau = Kp (q_d - q) + Kd (qd_d - qd), Franka's own gravity
compensation, torques clipped at the joint limits.

*Contact mode* (where the planned contact point is over the phantom and less than
``contact_mode_distance`` above the depth's skin, i.e. the safety stage's slow approach zone): a
hybrid position/force controller (Raibert and Craig, "Hybrid position/force control of
manipulators", ASME J. Dyn. Syst. Meas. Control 103:126-133, 1981) written as an impedance
(Hogan, "Impedance control", ASME JDSMC 107:1-24, 1985). Every direction but one is held by the
same joint impedance; the one direction w in joint space that moves the contact point along the
finger axis and nothing else (w = K^-1 J^T (J K^-1 J^T)^-1 u, u the finger axis, J the tactile
frame's Jacobian) has its stiffness and damping removed (K - c c^T, D - e e^T with c = K w /
sqrt(w^T K w), e likewise: two rank-one terms) and is driven instead by a spring along the finger
axis, stiffness ``contact_normal_stiffness``, damping ``contact_normal_damping``, its force clipped
at ``contact_force_saturation``, plus the planned motion's inverse dynamics M(q_d) qdd_d + c(q_d,
qd_d) fed forward (libfranka's ``Model::mass`` and ``Model::coriolis``). On the Panda this is a
1 kHz torque controller (libfranka's torque interface, as franka_ros' cartesian_impedance_example
runs), computing J, w, c, e every cycle; the finger axis is the skin normal within the planner's
tilt (measured: at most 15 degrees on planned exams). In the rehearsal the axis spring is a site
actuator pulling the tactile frame to a mocap frame at the planned one, the rank-one terms are
two fixed tendons whose coefficients are updated every ``soften_update`` (20 ms) along the plan,
and the feed-forward is added to the joint actuators; everything runs inside ``mujoco.rollout``.

Why: the skin (stiffness K_s) and the controller's axis (k_n) are two springs in series, so a skin
``o`` higher than the depth says changes the force by K_s k_n / (K_s + k_n) * o <= k_n * o, and the
clip bounds it whatever o: the force no longer depends on the joint impedance's posture-dependent
stiffness along the finger axis (1-6 kN/m on planned exams, which made a 3 mm skin error
38 N in the x2 stiffness case).
"""

from __future__ import annotations

import copy
import re
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from deepmp_edge.core.errors import InputError
from deepmp_edge.core.robot import TACTILE_OFFSET, panda_files
from deepmp_edge.rehearsal.config import TORQUE_LIMITS, RehearsalConfig
from deepmp_edge.safety.scene import RASTER_RES

__all__ = ["SimModel", "build_model", "require_mujoco", "ROBOT_BODIES", "PATCH_MASS", "SOFT_TENDONS", "normal_gains"]

#: Robot bodies carrying collision geometry that may move (panda_link0 is welded to the table).
ROBOT_BODIES = ("panda_link1", "panda_link2", "panda_link3", "panda_link4", "panda_link5", "panda_link6",
                "panda_link7", "panda_hand", "panda_leftfinger", "panda_rightfinger")
#: Mass of the patch and its mount on the spring, kg.
PATCH_MASS = 0.05
#: Radius of the patch's domed contact surface, m: the sphere inscribed in the safety stage's
#: patch box (half width 10 mm), its tip at the contact point.
PATCH_SPHERE = 0.010
#: Stiff contact of the patch and the links with the table and the phantom's surface.
HARD_SOLREF = (0.002, 1.0)
HARD_SOLIMP = (0.95, 0.99, 0.001, 0.5, 2.0)
#: The patch's own contact with the skin and the table: a time constant of five steps. At two
#: (MuJoCo's lower bound) the 50 g patch chatters at 500 Hz on the height field's prisms.
PATCH_SOLREF = (0.005, 1.0)
#: The contact controller's two rank-one tendons: they take the joint impedance's stiffness and
#: damping out of the finger-axis direction (see :func:`deepmp_edge.rehearsal.run.soft_directions`).
SOFT_TENDONS = ("soften_k", "soften_d")


def require_mujoco():
    """Import mujoco, or say how to install it (an InputError: the environment lacks the extra)."""
    try:
        import mujoco
    except ImportError:
        raise InputError("rehearsal needs MuJoCo: pip install 'deepmp-edge[sim]'") from None
    return mujoco


@dataclass(frozen=True)
class SimModel:
    """A compiled rehearsal scene and where to find things in its state and sensor arrays.

    Attributes
    ----------
    model : mujoco.MjModel, free-motion mode (joint impedance; Cartesian actuators off)
    contact_model : mujoco.MjModel, contact mode (the joint impedance without its stiffness and
        damping along the finger axis, and a force-limited spring along that axis), same state
        layout
    arm_qpos, arm_dof : array of int (7,), qpos / dof addresses of the arm joints
    patch_qpos : int, qpos address of the patch spring (indentation, m)
    soft_wrap : array of int (2, 7), ``wrap_prm`` addresses of the :data:`SOFT_TENDONS`' joint
        coefficients (joint order)
    stiffness : float, N/m, the patch spring;  damping : float, N s/m
    sensors : dict name -> slice into sensordata
    contact_bodies : tuple of str, the bodies with an 'other contact' sensor
    """

    model: object
    contact_model: object
    arm_qpos: np.ndarray
    arm_dof: np.ndarray
    patch_qpos: int
    soft_wrap: np.ndarray
    stiffness: float
    damping: float
    sensors: dict
    contact_bodies: tuple


@lru_cache(maxsize=1)
def _urdf_text() -> str:
    urdf, _, share = panda_files()
    txt = urdf.read_text()
    txt = re.sub(r"<visual>.*?</visual>", "", txt, flags=re.S)  # DAE visuals: not needed, not loadable
    txt = txt.replace("package://", str(share) + "/")
    txt = re.sub(r'(<joint name="panda_finger_joint\d" type=")prismatic(")', r"\1fixed\2", txt)
    return re.sub(r"<mimic[^>]*/>", "", txt)


def phantom_raster(scene, skin_offset: float = 0.0, res: float | None = None):
    """Heights of the phantom above the table on a regular grid, for a MuJoCo height field.

    Returns
    -------
    centre : array (2,), xy of the grid centre, m
    half : array (2,), half extents in x and y, m
    heights : array (ny, nx), height above the table, m, >= 0 (row = y, column = x)
    """
    res = RASTER_RES if res is None else res
    lo, hi = scene.phantom_bounds
    lo, hi = lo[:2] - 3 * res, hi[:2] + 3 * res
    n = np.ceil((hi - lo) / res).astype(int) + 1
    xs, ys = lo[0] + res * np.arange(n[0]), lo[1] + res * np.arange(n[1])
    gx, gy = np.meshgrid(xs, ys)  # [ny, nx]
    h = scene.surface_height(np.column_stack([gx.ravel(), gy.ravel()])).reshape(gy.shape) - scene.table_height
    h = np.where(h > 1e-4, h + skin_offset, 0.0)
    h = np.clip(h, 0.0, None)
    return np.array([(xs[0] + xs[-1]) / 2, (ys[0] + ys[-1]) / 2]), np.array([(xs[-1] - xs[0]) / 2, (ys[-1] - ys[0]) / 2]), h


def normal_gains(cfg: RehearsalConfig) -> tuple[float, float]:
    """Stiffness (N/m) and damping (N s/m) of the contact controller along the finger axis."""
    return float(cfg.contact_stiffness), float(cfg.contact_damping)


def build_model(scene, stiffness: float, skin_offset: float = 0.0, config: RehearsalConfig | None = None) -> SimModel:
    """Compile the rehearsal scene.

    Parameters
    ----------
    scene : deepmp_edge.safety.Scene (base frame, metres)
    stiffness : float, N/m, the silicone spring under the patch
    skin_offset : float, m, raise (> 0) or lower the phantom's surface where the phantom is
    config : RehearsalConfig (gains, friction, damping, armature, timestep)
    """
    mujoco = require_mujoco()
    cfg = config or RehearsalConfig()
    spec = mujoco.MjSpec.from_string(_urdf_text())
    spec.compiler.fusestatic = False
    spec.option.timestep = cfg.timestep
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    for g in spec.geoms:  # the robot touches the world, never itself
        g.contype, g.conaffinity = 2, 0
    for b in spec.bodies:
        if b.name.startswith("panda_"):
            b.gravcomp = 1.0
    joints = [spec.joint(f"panda_joint{i}") for i in range(1, 8)]
    for j, tau, kp, kd in zip(joints, TORQUE_LIMITS, cfg.kp, cfg.kd):
        j.armature = cfg.armature
        j.actgravcomp = True
        j.actfrclimited = mujoco.mjtLimited.mjLIMITED_TRUE
        j.actfrcrange = [-tau, tau]
        a = spec.add_actuator()
        a.name, a.target, a.trntype = f"imp_{j.name}", j.name, mujoco.mjtTrn.mjTRN_JOINT
        a.gaintype, a.biastype = mujoco.mjtGain.mjGAIN_FIXED, mujoco.mjtBias.mjBIAS_AFFINE
        a.gainprm[0] = kp
        a.biasprm[:3] = [0.0, -kp, -kd]
        a.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE

    finger = spec.body("panda_leftfinger")
    finger.add_site(name="tactile_contact", pos=TACTILE_OFFSET.tolist(), size=[0.002])
    patch = finger.add_body(name="tactile_patch", gravcomp=1.0)
    patch.add_joint(name="skin", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 0, -1], stiffness=[stiffness, 0, 0],
                    damping=stiffness * cfg.damping_time, range=[0.0, cfg.max_compression],
                    limited=mujoco.mjtLimited.mjLIMITED_TRUE)
    centre = TACTILE_OFFSET - np.array([0.0, 0.0, PATCH_SPHERE])  # its tip is the contact point
    patch.add_geom(name="patch", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[PATCH_SPHERE, 0, 0], pos=centre.tolist(),
                   mass=PATCH_MASS, contype=2, conaffinity=0, priority=2, solref=list(PATCH_SOLREF),
                   solimp=list(HARD_SOLIMP), friction=[cfg.friction, 0.005, 0.0001])

    world = spec.worldbody
    # the contact controller: a spring along the finger axis pulling the tactile frame to a
    # mocap frame at the planned one (site transmission with a refsite: length = displacement
    # of the site along the refsite's z), its force limited; and two rank-one tendons (fixed
    # tendons whose coefficients the rehearsal sets as the plan moves) that take the joint
    # impedance's stiffness and damping out of the direction in joint space that moves the
    # contact point along the finger axis and nothing else
    ref = world.add_body(name="tactile_ref", mocap=True)
    ref.add_site(name="tactile_ref", size=[0.002])
    a = spec.add_actuator()
    a.name, a.target, a.refsite, a.trntype = "normal", "tactile_contact", "tactile_ref", mujoco.mjtTrn.mjTRN_SITE
    a.gear = [0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
    a.gaintype, a.biastype = mujoco.mjtGain.mjGAIN_FIXED, mujoco.mjtBias.mjBIAS_AFFINE
    a.gainprm[0], a.biasprm[:3] = 0.0, [0.0, 0.0, 0.0]
    a.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE
    a.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
    a.forcerange = [-cfg.contact_force_saturation, cfg.contact_force_saturation]
    for name in SOFT_TENDONS:
        ten = spec.add_tendon(name=name)
        for j in joints:
            ten.wrap_joint(j.name, 1.0)
        a = spec.add_actuator()
        a.name, a.target, a.trntype = name, name, mujoco.mjtTrn.mjTRN_TENDON
        a.gaintype, a.biastype = mujoco.mjtGain.mjGAIN_FIXED, mujoco.mjtBias.mjBIAS_AFFINE
        a.gainprm[0], a.biasprm[:3] = 0.0, [0.0, 0.0, 0.0]
        a.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE
    world.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[2.0, 2.0, 0.1],
                   pos=[0.0, 0.0, scene.table_height], contype=0, conaffinity=2, priority=1,
                   solref=list(HARD_SOLREF), solimp=list(HARD_SOLIMP), friction=[0.5, 0.005, 0.0001])
    heights = None
    if scene.has_phantom:
        centre, half, heights = phantom_raster(scene, skin_offset)
        top = max(float(heights.max()), 1e-3)
        hf = spec.add_hfield(name="phantom", nrow=heights.shape[0], ncol=heights.shape[1],
                             size=[half[0], half[1], top, 0.005], userdata=(heights / top).ravel().tolist())
        world.add_geom(name="phantom", type=mujoco.mjtGeom.mjGEOM_HFIELD, hfieldname=hf.name,
                       pos=[centre[0], centre[1], scene.table_height], contype=0, conaffinity=2, priority=1,
                       solref=list(HARD_SOLREF), solimp=list(HARD_SOLIMP), friction=[cfg.friction, 0.005, 0.0001])

    def contact_sensor(name, objtype, objname, reftype, refname):
        s = spec.add_sensor(name=name, type=mujoco.mjtSensor.mjSENS_CONTACT)
        s.objtype, s.objname, s.reftype, s.refname = objtype, objname, reftype, refname
        s.intprm[:3] = [1 | 2, 3, 1]  # data: found, force (global frame); reduce: net force; one slot

    G, B = mujoco.mjtObj.mjOBJ_GEOM, mujoco.mjtObj.mjOBJ_BODY
    if heights is not None:
        contact_sensor("patch_phantom", G, "patch", G, "phantom")
    contact_sensor("patch_table", G, "patch", G, "table")
    for b in ROBOT_BODIES:
        contact_sensor(f"table_{b}", B, b, G, "table")
        if heights is not None:
            contact_sensor(f"phantom_{b}", B, b, G, "phantom")
    s = spec.add_sensor(name="contact_pos", type=mujoco.mjtSensor.mjSENS_FRAMEPOS)
    s.objtype, s.objname = mujoco.mjtObj.mjOBJ_SITE, "tactile_contact"
    for j in joints + [spec.joint("skin")]:
        s = spec.add_sensor(name=f"q_{j.name}", type=mujoco.mjtSensor.mjSENS_JOINTPOS)
        s.objtype, s.objname = mujoco.mjtObj.mjOBJ_JOINT, j.name
    s = spec.add_sensor(name="contact_axis", type=mujoco.mjtSensor.mjSENS_FRAMEZAXIS)
    s.objtype, s.objname = mujoco.mjtObj.mjOBJ_SITE, "tactile_contact"
    s = spec.add_sensor(name="normal_force", type=mujoco.mjtSensor.mjSENS_ACTUATORFRC)
    s.objtype, s.objname = mujoco.mjtObj.mjOBJ_ACTUATOR, "normal"
    s = spec.add_sensor(name="qd_skin", type=mujoco.mjtSensor.mjSENS_JOINTVEL)
    s.objtype, s.objname = mujoco.mjtObj.mjOBJ_JOINT, "skin"
    for j in joints:
        s = spec.add_sensor(name=f"tau_{j.name}", type=mujoco.mjtSensor.mjSENS_JOINTACTFRC)
        s.objtype, s.objname = mujoco.mjtObj.mjOBJ_JOINT, j.name

    model = spec.compile()
    if heights is not None:
        hid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_HFIELD, "phantom")
        adr = model.hfield_adr[hid]
        model.hfield_data[adr : adr + heights.size] = (heights / model.hfield_size[hid, 2]).ravel()
    # contact mode: the normal spring on; the tendons subtract c c^T (q_d - q) and e e^T (qd_d - qd)
    # (force = -ctrl + length, -ctrl + velocity; ctrl = the planned tendon length / velocity)
    contact = copy.deepcopy(model)
    kn, dn = normal_gains(cfg)
    act = {model.actuator(i).name: i for i in range(model.nu)}
    contact.actuator_gainprm[act["normal"], 0] = kn
    contact.actuator_biasprm[act["normal"], :3] = [0.0, -kn, -dn]
    contact.actuator_gainprm[act["soften_k"], 0] = -1.0
    contact.actuator_biasprm[act["soften_k"], :3] = [0.0, 1.0, 0.0]
    contact.actuator_gainprm[act["soften_d"], 0] = -1.0
    contact.actuator_biasprm[act["soften_d"], :3] = [0.0, 0.0, 1.0]
    wrap = []
    for name in SOFT_TENDONS:
        tid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TENDON, name)
        wrap.append(np.arange(model.tendon_adr[tid], model.tendon_adr[tid] + model.tendon_num[tid]))
    sensors, adr = {}, 0
    for i in range(model.nsensor):
        sensors[model.sensor(i).name] = slice(adr, adr + int(model.sensor_dim[i]))
        adr += int(model.sensor_dim[i])
    arm = [model.joint(f"panda_joint{i}") for i in range(1, 8)]
    return SimModel(
        model=model,
        contact_model=contact,
        arm_qpos=np.array([int(j.qposadr[0]) for j in arm]),
        arm_dof=np.array([int(j.dofadr[0]) for j in arm]),
        patch_qpos=int(model.joint("skin").qposadr[0]),
        soft_wrap=np.array(wrap),
        stiffness=float(stiffness),
        damping=float(stiffness * cfg.damping_time),
        sensors=sensors,
        contact_bodies=ROBOT_BODIES,
    )
