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

from dataclasses import replace
from pathlib import Path

import numpy as np

from deepmp_edge import safety
from deepmp_edge.core import preprocess, promp
from deepmp_edge.core.camera import Intrinsics, backproject, project, transform_points
from deepmp_edge.core.robot import HOME, forward_kinematics
from deepmp_edge.core.tasks import MODEL_TASKS, WPP_ANGLES, WPP_END_HEIGHT
from deepmp_edge.core.validate import InputError, as_array
from deepmp_edge.io.frame_gate import FrameGate, load_frame_gate
from deepmp_edge.io.inputs import check_depth, check_image
from deepmp_edge.io.zoo import ZOO_DIR, load_manifest, load_model
from deepmp_edge.planning import surface
from deepmp_edge.planning.camera_domain import check_camera_domain
from deepmp_edge.planning.conditioning import ConditioningStep, prior_covariance
from deepmp_edge.planning.config import PlanningConfig
from deepmp_edge.planning.consistency import check_frame_consistency
from deepmp_edge.planning.perception import DetectionError, check_phantom, depth_heights, detect_nipple, estimate_yaw
from deepmp_edge.planning.values import (
    ConditioningRefusal,
    Frame,
    ModelCard,
    OutOfDistribution,
    Perception,
    Plan,
    Prediction,
    SurfaceRefusal,
)
from deepmp_edge.planning.via_points import condition_rtp, condition_wpp
from deepmp_edge.planning.relief import nipple_relief
from deepmp_edge.safety.skin import ContactSkin, hole_skin
from deepmp_edge.safety.scene import level_camera
from deepmp_edge.safety.report import Check
from deepmp_edge.safety.task import TaskRefusal, require, task_checks

__all__ = [
    "Planner", "Plan", "Frame", "Perception", "Prediction", "ModelCard", "OutOfDistribution",
    "SurfaceRefusal", "ConditioningRefusal", "ContactMarginRefusal", "TASKS", "perceive", "plan_prediction",
    "wedge_goal",
]

TASKS = MODEL_TASKS


class ContactMarginRefusal(TaskRefusal):
    """A wedge that passes every task check but keeps less than the planner's
    ``PlanningConfig.wedge_min_contact`` of its length on the measured skin."""


# -- perception ------------------------------------------------------------------------------
def perceive(frame: Frame, config: PlanningConfig) -> Perception:
    """The frame's geometry (see :class:`Perception`).

    First the camera pose is corrected against the table (:func:`deepmp_edge.safety.scene.level_camera`);
    the corrected frame is the one every later step (and the plan) uses.

    Raises
    ------
    DetectionError : no table, or the camera is further off its calibration than
        ``config.max_camera_tilt`` / ``max_camera_offset``; no phantom-shaped object on the
        table, or no nipple; the image is texture-free or disagrees with the depth
        (:mod:`deepmp_edge.planning.consistency`)
    """
    cam = level_camera(frame.depth, frame.intrinsics, frame.extrinsics)
    if cam.tilt > config.max_camera_tilt or abs(cam.offset) > config.max_camera_offset:
        raise DetectionError(
            f"camera: the table is {np.degrees(cam.tilt):.1f} deg and {1000 * cam.offset:+.0f} mm off the calibrated "
            f"camera pose (at most {np.degrees(config.max_camera_tilt):.1f} deg and {1000 * config.max_camera_offset:.0f} mm"
            f" are corrected): recalibrate the camera")
    frame = replace(frame, extrinsics=cam.extrinsics)
    heights = depth_heights(frame.depth, frame.intrinsics, frame.extrinsics)  # shared by the checks below
    shape = check_phantom(frame.depth, frame.intrinsics, frame.extrinsics, config=config, heights=heights)
    check_frame_consistency(frame.image, frame.depth, frame.intrinsics, frame.extrinsics,
                            config=config.consistency, heights=heights)  # image vs depth
    scene = safety.scene_from_depth(frame.depth, frame.intrinsics, frame.extrinsics, replace(config.scene, level=False))
    nip = detect_nipple(frame.image, frame.depth, frame.intrinsics, frame.extrinsics, heights=heights)
    # the skin at the nipple is the detection's own height (the scene's raster cuts the bump's top)
    normal = surface.skin_normal(scene, nip.position[None, :2], config.normal_span)
    point = nip.position[None] - config.indentation * normal
    # ... but the task check measures the press on the scene, whose 5 mm grid can put the bump's
    # top lower still: press a little further where it would read less than the config's minimum
    short = config.min_scene_indentation - float(scene.normal_depth(point)[0])
    point = point - float(np.clip(short, 0.0, config.max_extra_indentation)) * normal
    contact = surface.Contact(point=point, normal=normal, skin=nip.position[None].copy())
    yaw = estimate_yaw(frame.depth, frame.intrinsics, frame.extrinsics, heights=heights)
    relief = nipple_relief(frame.depth, frame.intrinsics, frame.extrinsics, nip.pixel, nip.position[:2])
    holes = hole_skin(frame.depth, frame.intrinsics, frame.extrinsics, scene)
    return Perception(frame=frame, scene=scene, shape=shape, nipple=nip, nipple_contact=contact, yaw=yaw, camera=cam,
                      relief=relief, hole_skin=holes)


def wedge_goal(perception: Perception, path: int, end_height: float = WPP_END_HEIGHT) -> tuple[np.ndarray, np.ndarray]:
    """Target of wedge path ``path`` (1-7): its end on the skin (3,) and its 256x256 pixel (2,).

    Path k runs from the detected nipple at ``yaw + WPP_ANGLES[k - 1]`` to where the measured
    skin is ``end_height`` above the table (default ``WPP_END_HEIGHT``: the dataset's rule),
    :func:`surface.wedge_end` on the scene's base-frame height field; the pixel is that point
    seen through the camera scaled to the network image (as the datasets record it).

    Raises
    ------
    DetectionError : no skin ``end_height`` high in that direction
    """
    if not 1 <= int(path) <= len(WPP_ANGLES):
        raise InputError(f"path: expected 1..{len(WPP_ANGLES)}, got {path}")
    f = perception.frame
    angle = perception.yaw + float(WPP_ANGLES[int(path) - 1])
    pos = surface.wedge_end(perception.scene, perception.nipple.position[:2], angle, end_height)
    if pos is None:
        raise DetectionError(f"no skin {1000 * end_height:.0f} mm high along the wedge direction {angle:.2f} rad")
    small = f.intrinsics.scaled(preprocess.IMAGE_SIZE, preprocess.IMAGE_SIZE)
    pix = project(transform_points(np.linalg.inv(f.extrinsics), pos[None]), small)[0]
    return pos, pix


def _pixel_to_skin(perception: Perception, pixel256: np.ndarray) -> np.ndarray:
    """The skin point (3,) seen at a 256x256 network-image pixel."""
    f = perception.frame
    uv = np.asarray(pixel256, dtype=float) * np.array([f.intrinsics.width, f.intrinsics.height]) / preprocess.IMAGE_SIZE
    cam = backproject(uv[None], f.depth, f.intrinsics)
    if not np.all(np.isfinite(cam)):
        raise DetectionError(f"no valid depth at the target pixel {np.round(pixel256, 1).tolist()}")
    p = transform_points(f.extrinsics, cam)[0]
    return np.array([p[0], p[1], float(perception.scene.surface_height(p[None, :2])[0])])


def plan_prediction(
    pred: Prediction,
    perception: Perception,
    start: np.ndarray,
    safety_config: safety.SafetyConfig,
    config: PlanningConfig,
    goal_skin: np.ndarray | None = None,
    conditioning: bool = True,
    backward: np.ndarray | None = None,
    contact_margin: bool = True,
) -> Plan:
    """Condition a prediction on the measurement, make it safe, check its task.

    Parameters
    ----------
    pred : Prediction
    perception : Perception
    start : array (7,), the robot's state (the plan starts exactly there)
    goal_skin : array (3,), WPP: the wedge's end on the skin
    conditioning : False for the paper's pure-model setting (the safety stage only, no task checks)
    backward : array (K, 7), WPP: knots solved backwards from the wedge's end to ``start``
        (:func:`~deepmp_edge.planning.via_points.condition_wpp`)
    contact_margin : WPP: hold the wedge to the planner's ``config.wedge_min_contact`` on the
        measured skin, above the gate's ``task_contact_fraction``; False: the gate's minimum
        only (the exam's last resort for a wedge no shorter end brings above the margin)

    Raises
    ------
    ConditioningRefusal, IKError, safety.PlanRefused (TaskRefusal among them; a
    ContactMarginRefusal when only the planner's contact margin fails)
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
            weights, steps, goal, plan_cfg, plan_cov = condition_wpp(pred, perception, start, goal_skin, config, cov,
                                                                     backward)
    safe = safety.make_safe(weights, start, perception.scene, pred.task, safety_config, promp_config=plan_cfg,
                            weight_cov=plan_cov)
    if goal is not None:
        checks = task_checks(safe.q, ContactSkin(perception.scene, perception.hole_skin), goal, safety_config)
        require(checks, safe.report)
        if pred.task == "wpp" and contact_margin:  # the planner's own margin over the gate's minimum
            frac = next(c.value for c in checks if c.name == "task.wpp.contact_fraction")
            margin = Check("plan.wpp.contact_fraction", frac, config.wedge_min_contact, frac >= config.wedge_min_contact,
                           "share of the path length in contact with the measured skin; the planner's minimum, "
                           "above the plan-file gate's task_contact_fraction")
            try:
                require([margin], safe.report)
            except TaskRefusal as exc:
                raise ContactMarginRefusal(str(exc), safe.report) from None
    return Plan(
        task=pred.task, model_id=pred.card.model_id, sha256=pred.card.sha256, safe=safe, weights=safe.weights,
        weight_cov=plan_cov, promp=plan_cfg, raw_trajectory=pred.trajectory, ood_score=pred.ood_score,
        ood_threshold=pred.card.ood_threshold, target_pixel=pred.target_pixel,
        contact_end=forward_kinematics(safe.q[-1])[0], goal=goal, conditioning=steps,
        planning=config.to_dict() | {"conditioning": bool(conditioning),
                                     "camera_correction": None if perception.camera is None else perception.camera.to_dict()},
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
        self._frame_gate: FrameGate | None = None

    # -- zoo -------------------------------------------------------------------------------
    @property
    def manifest(self) -> dict:
        """The signed zoo manifest this planner loaded (checked once, at construction)."""
        return self._manifest

    @property
    def intrinsics_override(self) -> Intrinsics | None:
        """The camera given at construction, or None (the zoo card's camera is used)."""
        return self._intrinsics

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

    def frame_gate(self) -> FrameGate:
        """The zoo's frame-level OOD gate (:mod:`deepmp_edge.io.frame_gate`), checked against the
        planner's signed manifest and loaded once."""
        if self._frame_gate is None:
            self._frame_gate = load_frame_gate(self.zoo_dir, self._manifest)
        return self._frame_gate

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
        """:func:`perceive` (a refusal naming the model when no phantom is seen), then the
        frame-level OOD gate (issue 11: ``FrameOutOfDistribution``) on the frame perception
        accepted: the specific geometric reasons first, the statistical one after. The gate
        judges the frame once; every prediction made from this perception (an exam's reach and
        seven wedges) relies on it."""
        try:
            perception = perceive(frame, self.config)
        except DetectionError as exc:
            raise OutOfDistribution(self.model_id(task), str(exc)) from None
        self.frame_gate().check(perception.frame.image, perception.frame.depth, self.model_id(task))
        return perception

    def scene(self, depth: np.ndarray, task: str = "rtp"):
        """Collision scene (table plane and phantom surface, base frame) from a depth image."""
        return safety.scene_from_depth(depth, self.intrinsics(task), self.extrinsics(task), self.config.scene)

    def run_model(self, perception: Perception, task: str, target_pixel: np.ndarray | None = None,
                  start_state: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """The zoo model's outputs (batch 1: ``weights`` (1, K), ``trajectory`` (1, 150, 7),
        ``ood_score`` (1,)) on a perceived frame, fed as the card says (the one shared
        preprocessing; for a WPP model the target drawn into the image and encoded, relative
        to the detected nipple). No gate: :meth:`predict` judges the score, and the autoencoder
        gates' calibration (:mod:`deepmp_edge.bench.ae_gate`) scores the same inputs."""
        zm = self.zoo_model(task)
        f = perception.frame
        feeds: dict[str, np.ndarray] = {}
        if task == "wpp":
            small = preprocess.draw_target(preprocess.resize_image(f.image), target_pixel)
            feeds["image"] = preprocess.image_tensor(small)
            nipple256 = perception.nipple.pixel * preprocess.IMAGE_SIZE / np.array([f.intrinsics.width, f.intrinsics.height])
            feeds["target"] = preprocess.target_tensor(target_pixel, preprocess.target_encoding_of(zm.card), nipple256)
        else:
            feeds["image"] = preprocess.image_tensor(f.image)
        names = set(zm.input_names)
        if "points" in names:
            feeds["points"] = preprocess.point_cloud(f.depth, f.intrinsics, f.extrinsics)[None]
        if "start" in names:
            s0 = HOME.copy() if start_state is None else as_array("start_state", start_state, shape=(7,))
            feeds["start"] = s0[None].astype(np.float32)
        return zm.run(**feeds)

    def predict(self, perception: Perception, task: str, target_pixel: np.ndarray | None = None,
                start_state: np.ndarray | None = None) -> Prediction:
        """Run the zoo model on a frame perceived by :meth:`perceive` (which ran the frame gate);
        refuse it when the model's own autoencoder score is out of distribution."""
        mid = self.model_id(task)
        card = ModelCard.from_dict(mid, self.zoo_model(task).card)
        out = self.run_model(perception, task, target_pixel, start_state)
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
        if not conditioning:  # the raw network reads the image as taken: its camera must be a training one (issue 11)
            check_camera_domain(perception.camera, self.model_id(task))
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
