"""The edge planner: an RGB-D frame -> a verified, timed joint trajectory that does its task.

Values flow through functions (no torch anywhere)::

    Frame --perceive--> Perception --predict--> Prediction --plan_prediction--> Plan

- :func:`perceive`: the validated frame's geometry, computed once and shared by the OOD gate,
  the targets and the collision scene: table plane and skin (``safety.Scene``), the phantom's
  shape, the detected nipple pressed into the measured skin, the phantom's yaw.
- :func:`predict` (through a loaded zoo model): the network's ProMP weights, its trajectory, the
  OOD score, refused when out of distribution.
- :func:`plan_prediction`: the prediction conditioned on what is measured
  (:mod:`deepmp_edge.planning.conditioning`): q(0) = the robot's state, q(T) = IK of the measured
  goal contact on the model's wrist branch, and for a wedge the contact along the skin; then the
  safety stage; then the task checks (:mod:`deepmp_edge.safety.task`). ``conditioning=False``
  keeps the paper's pure-model setting (the safety stage only).

:class:`Planner` only caches the loaded zoo models, so a ROS node keeps one warm process.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from deepmp_edge.core import preprocess, promp
from deepmp_edge.core.camera import Intrinsics
from deepmp_edge.core.errors import Refusal
from deepmp_edge.core.promp import ProMPConfig
from deepmp_edge.core.robot import HOME, IKError, forward_kinematics, inverse_kinematics
from deepmp_edge.core.tasks import MODEL_TASKS, WPP_ANGLES, WPP_END_HEIGHT
from deepmp_edge.core.validate import InputError, as_array
from deepmp_edge import safety
from deepmp_edge.io.inputs import check_depth, check_image
from deepmp_edge.io.zoo import ZOO_DIR, load_manifest, load_model
from deepmp_edge.planning import surface
from deepmp_edge.planning.conditioning import ConditioningStep, condition_on_via_points, prior_covariance, refine
from deepmp_edge.planning.config import PlanningConfig
from deepmp_edge.planning.consistency import check_frame_consistency
from deepmp_edge.planning.perception import DetectionError, Detection, PhantomShape, check_phantom, detect_nipple, \
    edge_point, estimate_yaw
from deepmp_edge.safety.task import TaskGoal, require, task_checks

__all__ = [
    "Planner", "Plan", "Frame", "Perception", "Prediction", "ModelCard", "OutOfDistribution",
    "SurfaceRefusal", "ConditioningRefusal", "TASKS", "perceive", "plan_prediction", "wedge_goal",
    "wedge_start_state",
]

TASKS = MODEL_TASKS


class OutOfDistribution(Refusal):
    """The frame is unlike the model's training frames: no trajectory is produced.

    Two tests, both must pass: the depth shows a dome-shaped phantom on the table
    (:func:`deepmp_edge.planning.perception.check_phantom`), and the autoencoder's
    reconstruction error of the image is below the card's threshold.
    """

    def __init__(self, model_id: str, reason: str, score: float | None = None, threshold: float | None = None):
        super().__init__(f"out of distribution for {model_id}: {reason}")
        self.model_id, self.reason, self.score, self.threshold = model_id, reason, score, threshold


class ConditioningRefusal(Refusal):
    """The model and the measurement disagree by more than a stated bound: the model is not bent
    onto this scene (it may be predicting another phantom)."""


#: The old name of a surface refusal; a wedge that cannot be put onto the skin is a
#: :class:`ConditioningRefusal`.
SurfaceRefusal = ConditioningRefusal


@dataclass(frozen=True)
class Frame:
    """A validated RGB-D frame and the camera that took it.

    Attributes
    ----------
    image : array, shape (H, W, 3), uint8 RGB
    depth : array, shape (H, W), float metres (0 = invalid)
    intrinsics : Intrinsics
    extrinsics : array, shape (4, 4), camera pose in the base frame
    """

    image: np.ndarray
    depth: np.ndarray
    intrinsics: Intrinsics
    extrinsics: np.ndarray


@dataclass(frozen=True)
class Perception:
    """What the depth and the image show, computed once per frame.

    Attributes
    ----------
    scene : safety.Scene, table plane and skin (base frame)
    shape : PhantomShape, the dome's measured size
    nipple : Detection, the detected nipple (pixel, position on the depth)
    nipple_contact : surface.Contact (1 point), the nipple pressed into the measured skin
    yaw : float, rad, the phantom's major axis (half-turn ambiguity resolved towards +x)
    """

    frame: Frame
    scene: object
    shape: PhantomShape
    nipple: Detection
    nipple_contact: surface.Contact
    yaw: float


@dataclass(frozen=True)
class ModelCard:
    """The parts of a zoo model's card the planner uses (the card itself stays in ``raw``)."""

    model_id: str
    task: str
    sha256: str
    promp: ProMPConfig
    residual_cov: np.ndarray | None
    ood_threshold: float
    raw: dict = field(repr=False)

    @classmethod
    def from_dict(cls, model_id: str, card: dict) -> "ModelCard":
        cfg = ProMPConfig.from_dict(card["promp"]) if "promp" in card else ProMPConfig.for_task(card["task"])
        cov = np.asarray(card["residual_cov"], dtype=float) if "residual_cov" in card else None
        return cls(model_id=model_id, task=card["task"], sha256=card["sha256"], promp=cfg, residual_cov=cov,
                   ood_threshold=float(card["ood"]["threshold"]), raw=card)


@dataclass(frozen=True)
class Prediction:
    """A zoo model's output on one in-distribution frame.

    Attributes
    ----------
    card : ModelCard
    trajectory : array, shape (T, 7), the model's trajectory on the ProMP phase grid
    weights : array, shape (7 N,), its ProMP weights (d-DMP: the ridge fit of its rollout)
    ood_score : float
    target_pixel : array (2,) in the 256x256 network image (WPP), else None
    """

    card: ModelCard
    trajectory: np.ndarray
    weights: np.ndarray
    ood_score: float
    target_pixel: np.ndarray | None = None

    @property
    def task(self) -> str:
        return self.card.task


@dataclass
class Plan:
    """One verified segment.

    Attributes
    ----------
    task : 'rtp', 'wpp' or 'transfer'
    model_id, sha256 : the zoo model that produced it ('transfer', '' for a transfer)
    safe : safety.SafePlan (1 kHz t, q, qd, qdd and the SafetyReport, task checks included)
    weights : array (7 N,), the ProMP weights the plan follows (conditioned, made safe)
    weight_cov : array (7 N, 7 N), the regularised prior covariance it was conditioned with
    promp : ProMPConfig of ``weights`` (a conditioned wedge uses a finer basis than the model's)
    raw_trajectory : array (T, 7), the model's trajectory before conditioning and safety
    ood_score, ood_threshold : float, or None for a transfer
    target_pixel : array (2,) in the 256x256 network image (WPP), else None
    contact_end : array (3,), contact point of the final sample, base frame
    goal : safety.task.TaskGoal or None (a transfer has none)
    conditioning : list of ConditioningStep (empty with ``conditioning=False``)
    """

    task: str
    model_id: str
    sha256: str
    safe: safety.SafePlan
    weights: np.ndarray
    weight_cov: np.ndarray | None
    promp: ProMPConfig
    raw_trajectory: np.ndarray
    ood_score: float | None
    ood_threshold: float | None
    target_pixel: np.ndarray | None = None
    contact_end: np.ndarray = field(default_factory=lambda: np.zeros(3))
    goal: TaskGoal | None = None
    conditioning: list = field(default_factory=list)
    planning: dict = field(default_factory=dict)

    @property
    def duration(self) -> float:
        return float(self.safe.t[-1])

    def extra(self) -> dict:
        """What the plan file records beside the trajectory."""
        return {
            "task": self.task,
            "model": self.model_id,
            "model_sha256": self.sha256,
            "promp": self.promp.to_dict(),
            "weights": self.weights.tolist(),
            "ood_score": self.ood_score,
            "ood_threshold": self.ood_threshold,
            "target_pixel_256": None if self.target_pixel is None else self.target_pixel.tolist(),
            "contact_end": self.contact_end.tolist(),
            "task_goal": None if self.goal is None else self.goal.to_dict(),
            "conditioning": [c.to_dict() for c in self.conditioning],
            "planning_config": self.planning,
        }


# -- perception ------------------------------------------------------------------------------
def perceive(frame: Frame, config: PlanningConfig) -> Perception:
    """The frame's geometry (see :class:`Perception`).

    Raises
    ------
    DetectionError : no phantom-shaped object on the table, or no nipple; the image is
        texture-free or disagrees with the depth (:mod:`deepmp_edge.planning.consistency`)
    """
    shape = check_phantom(frame.depth, frame.intrinsics, frame.extrinsics)
    check_frame_consistency(frame.image, frame.depth, frame.intrinsics, frame.extrinsics)  # image vs depth
    scene = safety.scene_from_depth(frame.depth, frame.intrinsics, frame.extrinsics)
    nip = detect_nipple(frame.image, frame.depth, frame.intrinsics, frame.extrinsics)
    contact = surface.skin_contact(scene, nip.position[None, :2], config.indentation, config.normal_span)
    yaw = estimate_yaw(frame.depth, frame.intrinsics, frame.extrinsics)
    return Perception(frame=frame, scene=scene, shape=shape, nipple=nip, nipple_contact=contact, yaw=yaw)


def wedge_goal(perception: Perception, path: int, end_height: float = WPP_END_HEIGHT) -> tuple[np.ndarray, np.ndarray]:
    """Target of wedge path ``path`` (1-7): its end on the skin (3,) and its 256x256 pixel (2,).

    Path k runs from the detected nipple at ``yaw + WPP_ANGLES[k - 1]`` to where the skin is
    ``end_height`` above the table (default ``WPP_END_HEIGHT``: the dataset's rule, measured on
    the depth).
    """
    if not 1 <= int(path) <= len(WPP_ANGLES):
        raise InputError(f"path: expected 1..{len(WPP_ANGLES)}, got {path}")
    f = perception.frame
    angle = perception.yaw + float(WPP_ANGLES[int(path) - 1])
    pos, pix = edge_point(perception.nipple.position, angle, f.depth, f.intrinsics, f.extrinsics,
                          end_height=end_height)
    return pos, pix


def _pixel_to_skin(perception: Perception, pixel256: np.ndarray) -> np.ndarray:
    """The skin point (3,) seen at a 256x256 network-image pixel."""
    f = perception.frame
    from deepmp_edge.core.camera import backproject, transform_points

    uv = np.asarray(pixel256, dtype=float) * np.array([f.intrinsics.width, f.intrinsics.height]) / preprocess.IMAGE_SIZE
    cam = backproject(uv[None], f.depth, f.intrinsics)
    if not np.all(np.isfinite(cam)):
        raise DetectionError(f"no valid depth at the target pixel {np.round(pixel256, 1).tolist()}")
    p = transform_points(f.extrinsics, cam)[0]
    return np.array([p[0], p[1], float(perception.scene.surface_height(p[None, :2])[0])])


# -- conditioning ----------------------------------------------------------------------------
def _goal_state(q_model_end: np.ndarray, contact: surface.Contact, config: PlanningConfig, what: str) -> np.ndarray:
    """IK of the goal contact seeded by the model's q(T) (its wrist branch), with the bounds."""
    p_model = forward_kinematics(q_model_end)[0]
    off = float(np.linalg.norm(p_model - contact.point[0]))
    bound = config.rtp_max_goal_disagreement
    if off > bound:
        raise ConditioningRefusal(
            f"{what}: the model's final contact is {1000 * off:.0f} mm from the measured goal "
            f"(at most {1000 * bound:.0f} mm may be corrected): it does not predict this scene")
    q_goal = surface.contact_state(q_model_end, contact, 0, config.rest_gain)
    move = float(np.max(np.abs(q_goal - q_model_end)))
    if move > config.max_goal_joint_change:
        raise ConditioningRefusal(
            f"{what}: the goal's inverse kinematics moves a joint {move:.2f} rad from the model's final "
            f"posture (at most {config.max_goal_joint_change} rad)")
    return q_goal


def _step(name: str, before: np.ndarray, after: np.ndarray, detail: str) -> ConditioningStep:
    """How far a conditioning step moved the trajectory (T, 7) and its contact point."""
    dj = float(np.max(np.abs(after - before)))
    idx = np.linspace(0, len(before) - 1, 16).astype(int)
    dc = float(np.max(np.linalg.norm(forward_kinematics(after[idx])[0] - forward_kinematics(before[idx])[0], axis=1)))
    return ConditioningStep(name, dj, dc, detail)


def condition_rtp(pred: Prediction, perception: Perception, start: np.ndarray, config: PlanningConfig,
                  cov: np.ndarray) -> tuple[np.ndarray, list[ConditioningStep], TaskGoal]:
    """RTP weights conditioned on q(0) = ``start`` and q(T) = IK of the measured nipple contact."""
    cfg = pred.card.promp
    q_goal = _goal_state(pred.trajectory[-1], perception.nipple_contact, config, "rtp")
    w1 = condition_on_via_points(pred.weights, cov, np.array([0.0, 1.0]), np.stack([start, q_goal]), 1e-5, cfg)
    q0 = promp.weights_to_trajectory(pred.weights, cfg)
    q1 = promp.weights_to_trajectory(w1, cfg)
    steps = [_step("start+goal", q0, q1, f"q(0) = robot state, q(T) = IK of the nipple contact "
                   f"({1000 * np.linalg.norm(forward_kinematics(pred.trajectory[-1])[0] - perception.nipple_contact.point[0]):.1f}"
                   f" mm from the model's)")]
    return w1, steps, TaskGoal("rtp", perception.nipple_contact.point[0]), cfg, cov


def condition_wpp(pred: Prediction, perception: Perception, start: np.ndarray, goal_skin: np.ndarray,
                  config: PlanningConfig, cov: np.ndarray) -> tuple[np.ndarray, list[ConditioningStep], TaskGoal]:
    """WPP weights conditioned on the robot's state, the measured wedge end and the skin between.

    The contact path runs on the measured skin from where the robot's finger is (it must be at
    the nipple) to the target's point, paced like the model; IK knots seeded by the model's
    joint increments are the ProMP's via-points.
    """
    cfg = pred.card.promp
    scene = perception.scene
    p_start = forward_kinematics(start)[0]
    off = float(np.linalg.norm(p_start - perception.nipple_contact.point[0]))
    if off > config.wpp_max_start_offset:
        raise ConditioningRefusal(
            f"wpp: the robot's finger is {1000 * off:.0f} mm from the nipple contact (a wedge path starts "
            f"there; at most {1000 * config.wpp_max_start_offset:.0f} mm): reach the nipple first (task rtp)")
    end = surface.skin_contact(scene, goal_skin[None, :2], config.indentation, config.normal_span)
    # what the model is trusted for here is the motion: its displacement from its own start must
    # match the measured wedge (its absolute start is conditioned away: q(0) = the robot's state)
    p_model = forward_kinematics(pred.trajectory[[0, -1]])[0]
    moved, wedge = p_model[1] - p_model[0], end.point[0] - perception.nipple_contact.point[0]
    off_m = float(np.linalg.norm(moved[:2] - wedge[:2]))
    if off_m > config.wpp_max_motion_disagreement:
        raise ConditioningRefusal(
            f"wpp: the model's wedge ({1000 * np.linalg.norm(moved[:2]):.0f} mm towards "
            f"{np.degrees(np.arctan2(moved[1], moved[0])):+.0f} deg) is {1000 * off_m:.0f} mm from the measured one "
            f"({1000 * np.linalg.norm(wedge[:2]):.0f} mm towards {np.degrees(np.arctan2(wedge[1], wedge[0])):+.0f} deg;"
            f" at most {1000 * config.wpp_max_motion_disagreement:.0f} mm): it does not predict this wedge")
    n_t = len(pred.trajectory)
    idx = np.unique(np.round(np.linspace(0, n_t - 1, config.wedge_knots)).astype(int))
    z = promp.phase(n_t)[idx]
    model_xy = forward_kinematics(pred.trajectory[idx])[0][:, :2]
    xy, clipped = surface.wedge_line(p_start[:2], end.point[0, :2], model_xy, config.max_lateral)
    measured = surface.skin_contact(scene, xy, config.indentation, config.normal_span)
    axis0 = -forward_kinematics(start)[1][:, 2]  # the finger's axis where the robot is
    normal = surface.cap_tilt(surface.smooth_normals(measured.normal, first=axis0), config.max_finger_tilt)
    contact = surface.Contact(point=np.vstack([p_start, (measured.skin - config.indentation * normal)[1:]]),
                              normal=normal, skin=measured.skin)
    rotations = surface.wedge_rotations(forward_kinematics(start)[1], normal, end.point[0, :2] - p_start[:2])
    knots = surface.surface_knots(start, contact, rotations, config.rest_gain)
    mean_f, cov_f, fine = refine(pred.weights, cov, cfg, config.wedge_basis)
    floor = prior_covariance(None, fine, config.prior_floor_std, config.prior_length * 10 / config.wedge_basis)
    w1 = condition_on_via_points(mean_f, cov_f + floor, z, knots,
                                 np.r_[1e-5, np.full(len(z) - 2, config.via_std), 1e-5], fine)
    q0 = promp.weights_to_trajectory(pred.weights, cfg)
    q1 = promp.weights_to_trajectory(w1, fine)
    steps = [_step("surface", q0, q1, f"{len(z)} contact via-points on the measured skin from the robot's "
                   f"state to the wedge end; the model's motion is {1000 * off_m:.0f} mm from the measured wedge; "
                   f"sideways deviation clipped by {1000 * clipped:.1f} mm")]
    return w1, steps, TaskGoal("wpp", end.point[0], start=p_start), fine, cov_f + floor


def wedge_start_state(pred: Prediction, perception: Perception, goal_skin: np.ndarray,
                      config: PlanningConfig, extra_seeds: int = 16) -> np.ndarray:
    """A posture at the nipple (7,) from which wedge ``goal_skin`` can be followed.

    Solved backwards: the wedge's end posture by IK from the model's own q(T) (its wrist
    branch) or, failing that, from a fixed set of seeds around HOME, then the contact chain
    from the end back to the nipple. An exam transfers the robot to this posture (lifting off
    the nipple and coming down again) when the wedge cannot be followed from where it is.

    Raises
    ------
    IKError : no seed gives a chain from the wedge's end back to the nipple
    """
    scene = perception.scene
    p0 = perception.nipple_contact.point[0]
    end = surface.skin_contact(scene, goal_skin[None, :2], config.indentation, config.normal_span).point[0]
    d = end[:2] - p0[:2]
    xy = p0[:2] + np.linspace(0.0, 1.0, config.wedge_knots)[:, None] * d
    measured = surface.skin_contact(scene, xy, config.indentation, config.normal_span)
    normal = surface.cap_tilt(surface.smooth_normals(measured.normal), config.max_finger_tilt)
    points = measured.skin - config.indentation * normal
    points[0] = p0
    back = surface.Contact(point=points[::-1], normal=normal[::-1], skin=measured.skin[::-1])
    rng = np.random.default_rng(7919)
    seeds = [pred.trajectory[-1]] + [HOME + rng.normal(0.0, 0.6, 7) for _ in range(extra_seeds)]
    for seed in seeds:
        z = -normal[-1]
        y = surface.level_y(d, forward_kinematics(np.clip(seed, -2.8, 2.8))[1][:, 1])
        y = y - (y @ z) * z
        y /= np.linalg.norm(y)
        r_end = np.column_stack([np.cross(y, z), y, z])
        try:
            q_end = inverse_kinematics(points[-1], rotation=r_end, q0=seed, rest_gain=config.rest_gain)
            rots = surface.wedge_rotations(r_end, back.normal, -d)
            return surface.surface_knots(q_end, back, rots, config.rest_gain)[-1]
        except IKError:
            continue
    raise IKError(f"no posture at the nipple follows the wedge to ({end[0]:.3f}, {end[1]:.3f}) m", 0.0, seeds[0])


def plan_prediction(
    pred: Prediction,
    perception: Perception,
    start: np.ndarray,
    safety_config: safety.SafetyConfig,
    config: PlanningConfig,
    goal_skin: np.ndarray | None = None,
    conditioning: bool = True,
) -> Plan:
    """Condition a prediction on the measurement, make it safe, check its task.

    Parameters
    ----------
    pred : Prediction
    perception : Perception
    start : array (7,), the robot's state (the plan starts exactly there)
    goal_skin : array (3,), WPP: the wedge's end on the skin
    conditioning : False for the paper's pure-model setting (the safety stage only, no task checks)

    Raises
    ------
    ConditioningRefusal, IKError, safety.PlanRefused (TaskRefusal among them)
    """
    start = as_array("start_state", start, shape=(7,))
    cfg = pred.card.promp
    cov = prior_covariance(pred.card.residual_cov, cfg, config.prior_floor_std, config.prior_length)
    steps: list[ConditioningStep] = []
    goal = None
    weights = pred.weights
    plan_cfg, plan_cov = cfg, cov
    if conditioning:
        if pred.task == "rtp":
            weights, steps, goal, plan_cfg, plan_cov = condition_rtp(pred, perception, start, config, cov)
        else:
            if goal_skin is None:
                raise InputError("wpp: the wedge's goal on the skin is required")
            weights, steps, goal, plan_cfg, plan_cov = condition_wpp(pred, perception, start, goal_skin, config, cov)
    safe = safety.make_safe(weights, start, perception.scene, pred.task, safety_config, promp_config=plan_cfg,
                            weight_cov=plan_cov)
    if goal is not None:
        require(task_checks(safe.q, perception.scene, goal, safety_config), safe.report)
    return Plan(
        task=pred.task, model_id=pred.card.model_id, sha256=pred.card.sha256, safe=safe, weights=safe.weights,
        weight_cov=plan_cov, promp=plan_cfg, raw_trajectory=pred.trajectory, ood_score=pred.ood_score,
        ood_threshold=pred.card.ood_threshold, target_pixel=pred.target_pixel,
        contact_end=forward_kinematics(safe.q[-1])[0], goal=goal, conditioning=steps,
        planning=config.to_dict() | {"conditioning": bool(conditioning)},
    )


class Planner:
    """Loads zoo models once and turns RGB-D frames into safe plans that do their task.

    Parameters
    ----------
    model : str
        Zoo model name without the task, e.g. 'cnn_residual', 'cnn', 'fc', 'pointnet', 'ddmp'.
    zoo_dir : path, optional
        Folder with ``manifest.json`` (default: the installed zoo, ``DEEPMP_EDGE_ZOO`` overrides).
    threads : int, optional
        onnxruntime intra-op threads.
    safety_config : safety.SafetyConfig, optional (default: ``SafetyConfig.load()``)
    config : PlanningConfig, optional
    intrinsics : Intrinsics, optional
        Overrides the camera recorded in the zoo card.
    """

    def __init__(
        self,
        model: str = "cnn_residual",
        zoo_dir: str | Path | None = None,
        threads: int | None = None,
        safety_config: safety.SafetyConfig | None = None,
        intrinsics: Intrinsics | None = None,
        config: PlanningConfig | None = None,
    ):
        self.model = model
        self.zoo_dir = Path(zoo_dir) if zoo_dir is not None else ZOO_DIR
        self.threads = threads
        self.safety_config = safety_config if safety_config is not None else safety.SafetyConfig.load()
        self.config = config if config is not None else PlanningConfig()
        self._intrinsics = intrinsics
        self._manifest = load_manifest(self.zoo_dir)
        self._models: dict[str, object] = {}

    # -- zoo -------------------------------------------------------------------------------
    def model_id(self, task: str) -> str:
        if task not in TASKS:
            raise InputError(f"task: expected one of {', '.join(TASKS)}, got {task!r}")
        mid = f"{self.model}-{task}"
        if mid not in self._manifest["models"]:
            have = sorted(m for m in self._manifest["models"] if m.endswith(f"-{task}") and not m.startswith("ae-"))
            raise InputError(f"model: no zoo model {mid!r} (available for {task}: {', '.join(have)})")
        return mid

    def zoo_model(self, task: str):
        """The loaded (sha256-checked) zoo model for ``task``, created once."""
        mid = self.model_id(task)
        if mid not in self._models:
            self._models[mid] = load_model(mid, self.zoo_dir, threads=self.threads)
        return self._models[mid]

    def card(self, task: str) -> ModelCard:
        return ModelCard.from_dict(self.model_id(task), self.zoo_model(task).card)

    def intrinsics(self, task: str = "rtp") -> Intrinsics:
        if self._intrinsics is not None:
            return self._intrinsics
        return Intrinsics.from_dict(self._manifest["models"][self.model_id(task)]["intrinsics"])

    def extrinsics(self, task: str = "rtp") -> np.ndarray:
        return np.asarray(self._manifest["models"][self.model_id(task)]["extrinsics"], dtype=float)

    # -- frames ----------------------------------------------------------------------------
    def frame(self, image: np.ndarray, depth: np.ndarray, task: str = "rtp") -> Frame:
        """Validate an RGB-D frame (raises InputError naming the problem)."""
        intr = self.intrinsics(task)
        return Frame(check_image(image, intr), check_depth(depth, intr), intr, self.extrinsics(task))

    def perceive(self, frame: Frame, task: str = "rtp") -> Perception:
        """:func:`perceive`, with a refusal naming the model when no phantom is seen."""
        try:
            return perceive(frame, self.config)
        except DetectionError as exc:
            raise OutOfDistribution(self.model_id(task), str(exc)) from None

    def scene(self, depth: np.ndarray, task: str = "rtp"):
        """Collision scene (table plane and phantom surface, base frame) from a depth image."""
        return safety.scene_from_depth(depth, self.intrinsics(task), self.extrinsics(task))

    def predict(self, perception: Perception, task: str, target_pixel: np.ndarray | None = None,
                start_state: np.ndarray | None = None) -> Prediction:
        """Run the zoo model on a perceived frame; refuse it when out of distribution."""
        mid = self.model_id(task)
        zm = self.zoo_model(task)
        card = ModelCard.from_dict(mid, zm.card)
        f = perception.frame
        feeds: dict[str, np.ndarray] = {}
        if task == "wpp":
            small = preprocess.draw_target(preprocess.resize_image(f.image), target_pixel)
            feeds["image"] = preprocess.image_tensor(small)
            feeds["target"] = preprocess.target_tensor(target_pixel)
        else:
            feeds["image"] = preprocess.image_tensor(f.image)
        names = set(zm.input_names)
        if "points" in names:
            feeds["points"] = preprocess.point_cloud(f.depth, f.intrinsics, f.extrinsics)[None]
        if "start" in names:
            s0 = HOME.copy() if start_state is None else as_array("start_state", start_state, shape=(7,))
            feeds["start"] = s0[None].astype(np.float32)
        out = zm.run(**feeds)
        score = float(out["ood_score"][0])
        if not np.isfinite(score) or score > card.ood_threshold:
            raise OutOfDistribution(mid, f"image reconstruction error {score:.5f} > threshold "
                                         f"{card.ood_threshold:.5f}", score, card.ood_threshold)
        raw = np.asarray(out["trajectory"][0], dtype=float)
        weights = (np.asarray(out["weights"][0], dtype=float) if "weights" in out
                   else promp.trajectory_to_weights(raw, card.promp))
        return Prediction(card=card, trajectory=raw, weights=weights, ood_score=score,
                          target_pixel=None if target_pixel is None else np.asarray(target_pixel, dtype=float))

    def nipple_state(self, perception: Perception, seed: np.ndarray | None = None) -> np.ndarray:
        """Joints with the patch pressed on the detected nipple, on ``seed``'s branch (default:
        the RTP model's final posture: where the reach ends)."""
        if seed is None:
            seed = self.predict(perception, "rtp").trajectory[-1]
        return surface.contact_state(seed, perception.nipple_contact, 0, self.config.rest_gain)

    # -- planning --------------------------------------------------------------------------
    def plan(
        self,
        image: np.ndarray,
        depth: np.ndarray,
        task: str = "rtp",
        target: np.ndarray | None = None,
        path: int | None = None,
        start_state: np.ndarray | None = None,
        conditioning: bool = True,
        perception: Perception | None = None,
    ) -> Plan:
        """Plan one segment from an RGB-D frame taken at the home pose.

        Parameters
        ----------
        image : array, shape (H, W, 3), uint8 RGB at the camera's resolution
        depth : array, shape (H, W), float metres or uint16 millimetres
        task : 'rtp' (robot state -> nipple) or 'wpp' (nipple -> towards the phantom's edge)
        target : array (2,), WPP target pixel (u, v) in the 256x256 network image
        path : int, WPP wedge-path number 1-7 (target relative to the detected nipple)
        start_state : array (7,), the robot's measured joints. Default: HOME for RTP; for WPP
            the contact at the detected nipple where the reach ends (:meth:`nipple_state`).
        conditioning : False for the pure-model setting (no via-points, no task checks)
        perception : a :class:`Perception` of this frame, to reuse (e.g. across an exam)

        Raises
        ------
        InputError : bad input
        OutOfDistribution : no phantom-shaped object in the depth, or the image is unlike the
            training images
        ConditioningRefusal, IKError : the model and the measurement disagree too much
        safety.PlanRefused : the safety stage refused, or the task checks failed (TaskRefusal)
        """
        if task not in TASKS:
            raise InputError(f"task: expected one of {', '.join(TASKS)}, got {task!r}")
        if task == "rtp" and (target is not None or path is not None):
            raise InputError("rtp: --target and --path apply to the wpp task only")
        if task == "wpp" and (target is None) == (path is None):
            raise InputError("wpp: give exactly one of a target pixel or a wedge-path number")
        if target is not None:
            target = as_array("target", target, shape=(2,))
            if np.any(target < 0) or np.any(target >= preprocess.IMAGE_SIZE):
                raise InputError(f"target: pixel {target.tolist()} is outside the 256x256 image")
        if path is not None and not 1 <= int(path) <= len(WPP_ANGLES):
            raise InputError(f"path: expected 1..{len(WPP_ANGLES)}, got {path}")
        start = None if start_state is None else as_array("start_state", start_state, shape=(7,))
        if perception is None:
            perception = self.perceive(self.frame(image, depth, task), task)
        goal_skin = None
        if task == "wpp":
            try:
                if path is not None:
                    goal_skin, target = wedge_goal(perception, int(path))
                else:
                    goal_skin = _pixel_to_skin(perception, target)
            except DetectionError as exc:
                raise OutOfDistribution(self.model_id(task), str(exc)) from None
            if start is None:
                start = self.nipple_state(perception)
        elif start is None:
            start = HOME.copy()
        pred = self.predict(perception, task, target, start)
        return plan_prediction(pred, perception, start, self.safety_config, self.config, goal_skin, conditioning)
