"""The Franka Emika Panda: model, limits, named frames, forward and inverse kinematics.

The URDF, collision meshes and SRDF come from the installed ``example-robot-data`` package
(found through its distribution metadata, never a machine path) and are loaded with pinocchio.
The fingers are locked, leaving the 7 arm joints in :data:`deepmp_edge.core.joints.JOINT_NAMES` order.

Two frames are added to the URDF's:

``tactile_contact``
    The palpation contact point: the centre of the uSkin patch on the left finger, offset
    ``TACTILE_OFFSET`` from ``panda_leftfinger`` (the reference kinematics); its z axis is the
    approach direction (the finger's axis, pointing out of the hand).
``camera_optical``
    The RealSense D435i colour optical frame on the hand (z forward along the hand axis,
    x right, y down in the image), offset ``CAMERA_OFFSET`` from ``panda_hand``.
"""

from __future__ import annotations

import math
import os
import re
import sys
import threading
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from deepmp_edge.core.joints import ACCELERATION_LIMITS, JERK_LIMITS, JOINT_NAMES, N_JOINTS
from deepmp_edge.core.validate import as_array
from deepmp_edge.core.errors import Refusal

__all__ = [
    "CAMERA_FRAME",
    "CONTACT_FRAME",
    "HOME",
    "IKError",
    "JointLimits",
    "Panda",
    "forward_kinematics",
    "frame_pose",
    "inverse_kinematics",
    "load_panda",
    "panda_files",
]

CONTACT_FRAME = "tactile_contact"
CAMERA_FRAME = "camera_optical"

#: Tactile patch centre in the ``panda_leftfinger`` frame, metres (docs/facts.md section 5).
TACTILE_OFFSET = np.array([0.015, 0.01, 0.067])
#: Camera optical centre in the ``panda_hand`` frame, metres: on the hand's side, 6.5 cm off
#: the axis and 4 cm up from the flange, looking along the hand axis.
CAMERA_OFFSET = np.array([0.065, 0.0, 0.04])
#: Rotation hand -> camera optical frame (columns: camera x, y, z in hand coordinates).
CAMERA_ROTATION = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])

#: The home configuration (rad): the camera optical centre 0.55 m above the table, looking
#: straight down at (0.48, -0.08) in the base frame (the middle of the four demonstration
#: regions), image up pointing away from the robot (+x).
HOME = np.array([-0.0332, -0.4312, -0.1248, -2.1016, -0.0523, 1.6732, 0.6441])


@dataclass(frozen=True)
class JointLimits:
    """Per-joint limits in :data:`JOINT_NAMES` order (rad, rad/s, rad/s^2, rad/s^3), each (7,)."""

    lower: np.ndarray
    upper: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    jerk: np.ndarray

    def to_dict(self) -> dict:
        return {k: getattr(self, k).tolist() for k in ("lower", "upper", "velocity", "acceleration", "jerk")}


@dataclass(frozen=True)
class Panda:
    """The loaded 7-DoF Panda (pinocchio model, collision geometry, limits, frame ids).

    ``model`` and ``collision`` are pinocchio objects; create a fresh ``pin.Data`` per thread.
    """

    model: object
    collision: object
    visual_path: Path
    srdf_path: Path
    package_dir: Path
    limits: JointLimits
    contact_frame: int
    camera_frame: int
    hand_frame: int


class IKError(Refusal):
    """Inverse kinematics found no joint-limit-respecting solution within tolerance."""

    def __init__(self, message: str, residual: float, q: np.ndarray):
        super().__init__(message)
        self.residual = residual
        self.q = q


def panda_files() -> tuple[Path, Path, Path]:
    """Locate the Panda URDF, SRDF and the ``share`` folder pinocchio resolves ``package://`` in.

    Returns
    -------
    (urdf, srdf, share) : paths inside the installed example-robot-data distribution.
    """
    site = _distribution_site("example-robot-data")
    if site is not None:
        share = site / "cmeel.prefix" / "share"
    else:  # a zip, an egg or a finder of its own: importlib.metadata's whole machinery
        import importlib.metadata

        try:
            dist = importlib.metadata.distribution("example-robot-data")
        except importlib.metadata.PackageNotFoundError:
            raise RuntimeError("example-robot-data is not installed (pip install example-robot-data)") from None
        share = Path(str(dist.locate_file("cmeel.prefix/share")))
    root = share / "example-robot-data" / "robots" / "panda_description"
    urdf, srdf = root / "urdf" / "panda.urdf", root / "srdf" / "panda.srdf"
    for p in (urdf, srdf):
        if not p.is_file():
            raise RuntimeError(f"example-robot-data is missing {p}")
    return urdf, srdf, share


def _distribution_site(name: str) -> Path | None:
    """The folder holding distribution ``name``'s ``.dist-info``, found the way
    ``importlib.metadata.distribution(name)`` finds a plain one (the first ``sys.path`` folder with a
    ``<name>-<version>.dist-info``, names compared PEP 503-normalised), or None (not found, or an
    ``.egg-info`` found first). Importing importlib.metadata (it imports email) was 30-50 ms of
    every cold ``deepmp-edge plan``."""
    want = re.sub(r"[-_.]+", "_", name).lower()
    for entry in sys.path:
        try:
            children = os.listdir(entry or ".")
        except OSError:  # not a folder (a zip, a missing path)
            continue
        for child in children:
            low = child.lower()
            if low.endswith((".dist-info", ".egg-info")) \
                    and re.sub(r"[-_.]+", "_", low.rpartition(".")[0].partition("-")[0]) == want:
                return Path(entry or ".") if low.endswith(".dist-info") else None  # an egg: the fallback
    return None


@lru_cache(maxsize=1)
def load_panda() -> Panda:
    """Load the Panda once per process (the model is immutable; callers make their own Data)."""
    import pinocchio as pin

    urdf, srdf, share = panda_files()
    # collision meshes only: the visual DAE meshes were parsed and dropped (0.7 s of every cold start)
    full, collision = pin.buildModelsFromUrdf(str(urdf), package_dirs=[str(share)],
                                              geometry_types=[pin.GeometryType.COLLISION])
    fingers = [full.getJointId(n) for n in ("panda_finger_joint1", "panda_finger_joint2")]
    q_lock = pin.neutral(full)
    model, collision = pin.buildReducedModel(full, collision, fingers, q_lock)
    names = tuple(model.names[1:])
    if names != JOINT_NAMES:
        raise RuntimeError(f"Panda URDF joint order {names} differs from {JOINT_NAMES}")

    finger = model.getFrameId("panda_leftfinger")
    hand = model.getFrameId("panda_hand")
    contact = model.addFrame(
        pin.Frame(
            CONTACT_FRAME,
            model.frames[finger].parentJoint,
            finger,
            model.frames[finger].placement * pin.SE3(np.eye(3), TACTILE_OFFSET),
            pin.FrameType.OP_FRAME,
        )
    )
    camera = model.addFrame(
        pin.Frame(
            CAMERA_FRAME,
            model.frames[hand].parentJoint,
            hand,
            model.frames[hand].placement * pin.SE3(CAMERA_ROTATION, CAMERA_OFFSET),
            pin.FrameType.OP_FRAME,
        )
    )
    collision.addAllCollisionPairs()
    pin.removeCollisionPairs(model, collision, str(srdf))
    limits = JointLimits(
        lower=np.array(model.lowerPositionLimit, dtype=float),
        upper=np.array(model.upperPositionLimit, dtype=float),
        velocity=np.array(model.velocityLimit, dtype=float),
        acceleration=ACCELERATION_LIMITS.copy(),
        jerk=JERK_LIMITS.copy(),
    )
    for arr in (limits.lower, limits.upper, limits.velocity, limits.acceleration, limits.jerk):
        arr.setflags(write=False)
    return Panda(
        model=model,
        collision=collision,
        visual_path=urdf,
        srdf_path=srdf,
        package_dir=share,
        limits=limits,
        contact_frame=contact,
        camera_frame=camera,
        hand_frame=hand,
    )


def _frame_id(panda: Panda, frame: str | int) -> int:
    if isinstance(frame, int):
        return frame
    model = panda.model
    held = _FRAME_IDS.get(id(model))
    if held is None or held[0] is not model:  # the model itself is kept: its id is never reused
        held = _FRAME_IDS[id(model)] = (model, {})
    fid = held[1].get(frame)
    if fid is None:
        fid = model.getFrameId(frame)
        if fid >= model.nframes:
            raise ValueError(f"frame: unknown frame {frame!r}")
        held[1][frame] = fid
    return fid


#: Frame ids by name per model (a model's frames never change after :func:`load_panda`).
_FRAME_IDS: dict = {}
#: One pinocchio Data per (thread, model) for :func:`inverse_kinematics` and
#: :func:`forward_kinematics`: every quantity they read (joint placements, Jacobian columns, the
#: frame's placement) is recomputed from q each time.
_IK_DATA = threading.local()
#: damping * identity per (damping, rows), read-only.
_DAMP: dict = {}


def _vector(name: str, value: object, shape: tuple) -> np.ndarray:
    """``as_array(name, value, shape=shape)`` with a fast path for a finite float64 array of
    that shape (the same array back, as as_array gives it; anything else goes through as_array,
    which raises where it would)."""
    if type(value) is np.ndarray and value.dtype == np.float64 and value.shape == shape \
            and np.isfinite(value).all():
        return value
    return as_array(name, value, shape=shape)


def _ik_data(model):
    held = getattr(_IK_DATA, "held", None)
    if held is None or held[0] is not model:
        held = _IK_DATA.held = (model, model.createData())
    return held[1]


def forward_kinematics(
    q: np.ndarray, frame: str | int = CONTACT_FRAME, panda: Panda | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Pose of ``frame`` in the base frame over a batch of configurations.

    Parameters
    ----------
    q : array, shape (T, 7) or (7,)
    frame : frame name or id (default: the tactile contact point)

    Returns
    -------
    position : array, shape (T, 3) or (3,), metres
    rotation : array, shape (T, 3, 3) or (3, 3), columns are the frame's axes
    """
    import pinocchio as pin

    panda = panda or load_panda()
    qq = as_array("q", q, ndim=(1, 2))
    single = qq.ndim == 1
    qq = qq[None] if single else qq
    if qq.shape[1] != N_JOINTS:
        raise ValueError(f"q: expected {N_JOINTS} joint columns, got {qq.shape[1]}")
    fid = _frame_id(panda, frame)
    data = _ik_data(panda.model)  # every joint placement and this frame's recomputed from q
    pos = np.empty((len(qq), 3))
    rot = np.empty((len(qq), 3, 3))
    model = panda.model
    for i, qi in enumerate(qq):  # the joints' placements, then this frame's only (not every frame's)
        pin.forwardKinematics(model, data, qi)
        m = pin.updateFramePlacement(model, data, fid)
        pos[i], rot[i] = m.translation, m.rotation
    return (pos[0], rot[0]) if single else (pos, rot)


def frame_pose(q: np.ndarray, frame: str | int, panda: Panda | None = None) -> np.ndarray:
    """Homogeneous transform base <- ``frame`` at one configuration, shape (4, 4)."""
    p, r = forward_kinematics(as_array("q", q, shape=(N_JOINTS,)), frame, panda)
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = r, p
    return t


def inverse_kinematics(
    position: np.ndarray,
    axis: np.ndarray | None = None,
    rotation: np.ndarray | None = None,
    q0: np.ndarray | None = None,
    frame: str | int = CONTACT_FRAME,
    *,
    tol: float = 1e-4,
    max_iter: int = 300,
    damping: float = 1e-3,
    margin: float = 0.03,
    rest_gain: float = 0.0,
    panda: Panda | None = None,
) -> np.ndarray:
    """Damped-least-squares IK for a frame's position plus its z axis or its full rotation.

    Parameters
    ----------
    position : array, shape (3,)
        Target position in the base frame, metres.
    axis : array, shape (3,), optional
        Target direction of the frame's z axis (5-DoF task; rotation about it is free).
    rotation : array, shape (3, 3), optional
        Full target orientation (6-DoF task). Give at most one of ``axis`` and ``rotation``.
    q0 : array, shape (7,), optional
        Initial guess (default: :data:`HOME`).
    tol : float
        Accepted residual: position error in metres plus orientation error in radians.
    margin : float
        Iterates are kept this far (rad) inside the position limits: a little more than the
        safety stage's start-state margin (``SafetyConfig.position_margin``, 0.02), so a posture
        solved here always passes as the start of the next segment (a wedge ending exactly on
        the 0.02 band was refused as the next one's start).
    rest_gain : float
        Gain of a null-space pull towards ``q0`` (0 = plain damped least squares). The arm is
        redundant for both tasks; a pull keeps the solution on the seed's branch (the elbow and
        wrist where they were) instead of drifting along the self-motion.

    Returns
    -------
    q : array, shape (7,), inside the joint limits. The iteration is the plain damped least
        squares loop (np.linalg solves, two kinematics passes) made cheaper, not changed: the same
        postures within 1e-9 rad (4e-15 rad on an exam's 368 calls) and the same failures, checked
        against that loop in tests/core/test_ik_reference.py.

    Raises
    ------
    IKError
        When the residual stays above ``tol`` (unreachable target, or a local minimum): after
        ``max_iter`` iterations, or as soon as it falls by less than 20 % over 20 iterations
        (pinned at a joint limit, stalled), which is where most of a failed call's time went.
    """
    import eigenpy  # pinocchio's own Eigen bindings (installed with it)
    import pinocchio as pin

    panda = panda or load_panda()
    target = _vector("position", position, (3,))
    if axis is not None and rotation is not None:
        raise ValueError("axis, rotation: give at most one of them")
    z_des = None
    if axis is not None:
        z_des = _vector("axis", axis, (3,))
        nrm = np.linalg.norm(z_des)
        if nrm < 1e-9:
            raise ValueError("axis: expected a non-zero direction")
        z_des = z_des / nrm
    r_des = None if rotation is None else _vector("rotation", rotation, (3, 3))
    if not damping > 0:  # the damped system is then positive definite: its Cholesky cannot fail
        raise ValueError(f"damping: expected > 0, got {damping}")
    fid = _frame_id(panda, frame)
    lo = panda.limits.lower + margin
    hi = panda.limits.upper - margin
    q = np.clip(_vector("q0", HOME if q0 is None else q0, (N_JOINTS,)).copy(), lo, hi)
    rest = q.copy()
    model = panda.model
    data = _ik_data(model)
    aligned = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
    n_rows = 3 if z_des is None and r_des is None else 5 if r_des is None else 6
    damp = _DAMP.get((damping, n_rows))
    if damp is None:
        damp = _DAMP[(damping, n_rows)] = damping * np.eye(n_rows)
        damp.setflags(write=False)
    err_norm, err_before = np.inf, np.inf
    for it in range(max_iter):
        pin.computeJointJacobians(model, data, q)  # one kinematics pass for the pose and the Jacobian
        m = pin.updateFramePlacement(model, data, fid)
        jac = pin.getFrameJacobian(model, data, fid, aligned)  # [6, 7]
        rot = m.rotation
        e_pos = target - m.translation
        err_norm = math.sqrt(e_pos @ e_pos)
        if z_des is not None:  # the axis error in the two directions across the axis: 5 independent rows
            z = rot[:, 2]
            c = np.array([z[1] * z_des[2] - z[2] * z_des[1], z[2] * z_des[0] - z[0] * z_des[2],
                          z[0] * z_des[1] - z[1] * z_des[0]])  # z x z_des (np.cross's products, 10x cheaper)
            xy = rot[:, :2].T  # [2, 3]
            e_rot = xy @ c
            e = np.concatenate([e_pos, e_rot])
            j = np.vstack([jac[:3], xy @ jac[3:]])
        elif r_des is not None:
            e_rot = rot @ pin.log3(rot.T @ r_des)
            e = np.concatenate([e_pos, e_rot])
            j = jac
        else:
            e_rot, e, j = None, e_pos, jac[:3]
        if e_rot is not None:
            err_norm += math.sqrt(e_rot @ e_rot)
        if err_norm < tol:
            return q
        if it % 20 == 19:  # a stalled iteration (pinned at a limit, a local minimum) will not converge
            if err_norm > 0.8 * err_before:
                break
            err_before = err_norm
        jjt = j @ j.T  # [R, R], full row rank away from singularities
        task = eigenpy.LLT(jjt + damp)  # Cholesky: a 5x5 solve through np.linalg costs 4x its arithmetic
        dq = j.T @ task.solve(e)
        if rest_gain > 0:  # damped least squares for the task, plus a pull towards the seed projected
            r = rest_gain * (rest - q)  # exactly onto the task's null space: r - J^T (J J^T)^-1 J r
            null = eigenpy.LLT(jjt)
            if null.info() == eigenpy.ComputationInfo.Success:
                dq += r - j.T @ null.solve(j @ r)
            else:  # singular: the pseudo-inverse's projector
                dq += (np.eye(N_JOINTS) - np.linalg.pinv(j, rcond=1e-6) @ j) @ r
        step = np.abs(dq).max()
        if step > 0.2:
            dq *= 0.2 / step
        q = np.minimum(np.maximum(q + dq, lo), hi)
    raise IKError(f"inverse kinematics did not converge: residual {err_norm:.2e} > {tol:.1e}", err_norm, q)
