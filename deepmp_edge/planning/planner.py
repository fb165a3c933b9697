"""The edge planner: an RGB-D frame from the home pose -> a verified, timed joint trajectory.

Pipeline (no torch anywhere): validate inputs -> shared preprocessing -> onnxruntime zoo model
(weights, trajectory, OOD score) -> refuse out-of-distribution images -> collision scene from the
depth image -> motion-safety stage (start-state conditioning, joint-limit projection, collision
check, retiming, independent verification). A :class:`Planner` loads each zoo model once and plans
repeatedly, so a ROS node keeps one warm process.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from deepmp_edge.core import preprocess
from deepmp_edge.core.camera import Intrinsics
from deepmp_edge.planning.perception import DetectionError, check_phantom
from deepmp_edge.io.inputs import check_depth, check_image
from deepmp_edge.core.promp import ProMPConfig, trajectory_to_weights
from deepmp_edge.core.robot import HOME, forward_kinematics, inverse_kinematics
from deepmp_edge.core.validate import InputError, as_array
from deepmp_edge.core.errors import Refusal

__all__ = ["Planner", "Plan", "Inference", "OutOfDistribution", "SurfaceRefusal", "TASKS"]

TASKS = ("rtp", "wpp")


class OutOfDistribution(Refusal):
    """The frame is unlike the model's training frames: no trajectory is produced.

    Two tests, both must pass: the depth shows a dome-shaped phantom on the table
    (:func:`deepmp_edge.planning.perception.check_phantom`), and the autoencoder's reconstruction error of the
    image is below the card's threshold.
    """

    def __init__(self, model_id: str, reason: str, score: float | None = None, threshold: float | None = None):
        super().__init__(f"out of distribution for {model_id}: {reason}")
        self.model_id, self.reason, self.score, self.threshold = model_id, reason, score, threshold


#: Largest move of a WPP contact point onto the measured skin before the prediction is refused, m.
MAX_SURFACE_CORRECTION = 0.04


class SurfaceRefusal(Refusal):
    """A wedge path is too far from the skin to be corrected onto it: the model is not trusted."""

    def __init__(self, model_id: str, correction: float):
        super().__init__(
            f"{model_id}: the predicted path is {1000 * correction:.0f} mm off the skin "
            f"(at most {1000 * MAX_SURFACE_CORRECTION:.0f} mm may be corrected)"
        )
        self.model_id, self.correction = model_id, correction


@dataclass
class Inference:
    """A zoo model's output on one validated, in-distribution frame."""

    task: str
    model_id: str
    card: dict
    image: np.ndarray
    depth: np.ndarray
    promp: ProMPConfig
    raw_trajectory: np.ndarray
    weights: np.ndarray
    ood_score: float
    ood_threshold: float
    target_pixel: np.ndarray | None = None


@dataclass
class Plan:
    """One verified segment.

    Attributes
    ----------
    task : 'rtp' or 'wpp'
    model_id, sha256 : the zoo model that produced it
    safe : safety.SafePlan (1 kHz t, q, qd, qdd and the SafetyReport)
    weights : array (7 N,), the model's ProMP weights (for d-DMP: the ProMP fit of its rollout)
    weight_cov : array (7 N, 7 N), the card's test-residual covariance (uncertainty band)
    raw_trajectory : array (T, 7), the model's trajectory before the safety stage
    ood_score, ood_threshold : float, or None for a geometric segment (exam returns)
    target_pixel : array (2,) in the 256x256 network image (WPP), else None
    contact_end : array (3,), contact point of the final sample, base frame
    surface_correction : float, WPP: largest move of the predicted contact onto the skin, m
    """

    task: str
    model_id: str
    sha256: str
    safe: object
    weights: np.ndarray
    weight_cov: np.ndarray
    promp: ProMPConfig
    raw_trajectory: np.ndarray
    ood_score: float | None
    ood_threshold: float | None
    target_pixel: np.ndarray | None = None
    contact_end: np.ndarray = field(default_factory=lambda: np.zeros(3))
    surface_correction: float | None = None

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
            "surface_correction": self.surface_correction,
        }


class Planner:
    """Loads zoo models once and turns RGB-D frames into safe plans.

    Parameters
    ----------
    model : str
        Zoo model name without the task, e.g. 'cnn_residual', 'cnn', 'fc', 'pointnet', 'ddmp'.
    zoo_dir : path, optional
        Folder with ``manifest.json`` (default: the committed zoo).
    threads : int, optional
        onnxruntime intra-op threads.
    safety_config : safety.SafetyConfig, optional
        Default: ``SafetyConfig.load()``.
    intrinsics : camera.Intrinsics, optional
        Overrides the camera recorded in the zoo card.
    """

    def __init__(
        self,
        model: str = "cnn_residual",
        zoo_dir: str | Path | None = None,
        threads: int | None = None,
        safety_config: object | None = None,
        intrinsics: Intrinsics | None = None,
    ):
        from deepmp_edge import safety

        from deepmp_edge.io.zoo import ZOO_DIR, load_manifest

        self.model = model
        self.zoo_dir = Path(zoo_dir) if zoo_dir is not None else ZOO_DIR
        self.threads = threads
        self.safety_config = safety_config if safety_config is not None else safety.SafetyConfig.load()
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
        from deepmp_edge.io.zoo import load_model

        mid = self.model_id(task)
        if mid not in self._models:
            self._models[mid] = load_model(mid, self.zoo_dir, threads=self.threads)
        return self._models[mid]

    def intrinsics(self, task: str = "rtp") -> Intrinsics:
        if self._intrinsics is not None:
            return self._intrinsics
        return Intrinsics.from_dict(self._manifest["models"][self.model_id(task)]["intrinsics"])

    def extrinsics(self, task: str = "rtp") -> np.ndarray:
        return np.asarray(self._manifest["models"][self.model_id(task)]["extrinsics"], dtype=float)

    # -- planning --------------------------------------------------------------------------
    def scene(self, depth: np.ndarray, task: str = "rtp"):
        """Collision scene (table plane and phantom surface, base frame) from a depth image."""
        from deepmp_edge import safety

        return safety.scene_from_depth(depth, self.intrinsics(task), self.extrinsics(task))

    def nipple_contact_state(self, image: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Joint state with the tactile patch on the detected nipple (the WPP start state)."""
        from deepmp_edge.planning.perception import detect_nipple

        det = detect_nipple(image, depth, self.intrinsics("wpp"), self.extrinsics("wpp"))
        return inverse_kinematics(det.position, axis=np.array([0.0, 0.0, -1.0]), q0=HOME)

    def wedge_target(self, image: np.ndarray, depth: np.ndarray, path: int) -> np.ndarray:
        """Target pixel (256x256 image) of wedge path ``path`` (1-7) relative to the detected nipple.

        Path k runs from the detected nipple at ``yaw + WPP_ANGLES[k - 1]`` (the dataset's
        numbering, in the phantom frame), with the yaw estimated from the footprint's major axis
        (a half-turn ambiguity: resolved towards the robot's +x axis), to where the skin is
        ``WPP_END_HEIGHT`` above the table, as in the dataset.
        """
        from deepmp_edge.sim.demonstrations import WPP_ANGLES, WPP_END_HEIGHT
        from deepmp_edge.planning.perception import detect_nipple, edge_point, estimate_yaw

        if not 1 <= int(path) <= len(WPP_ANGLES):
            raise InputError(f"path: expected 1..{len(WPP_ANGLES)}, got {path}")
        intr, ext = self.intrinsics("wpp"), self.extrinsics("wpp")
        det = detect_nipple(image, depth, intr, ext)
        angle = estimate_yaw(depth, intr, ext) + float(WPP_ANGLES[int(path) - 1])
        _, pix = edge_point(det.position, angle, depth, intr, ext, end_height=WPP_END_HEIGHT)
        return pix

    def infer(
        self,
        image: np.ndarray,
        depth: np.ndarray,
        task: str = "rtp",
        target: np.ndarray | None = None,
        path: int | None = None,
        start_state: np.ndarray | None = None,
    ) -> "Inference":
        """Validate a frame, refuse it if out of distribution, and run the zoo model on it.

        Parameters are those of :meth:`plan`. ``start_state`` is only fed to models that take it
        (d-DMP); without it, HOME (RTP) or the IK contact pose at the detected nipple (WPP).
        """
        mid = self.model_id(task)
        intr = self.intrinsics(task)
        img = check_image(image, intr)
        dep = check_depth(depth, intr)
        try:
            check_phantom(dep, intr, self.extrinsics(task))
        except DetectionError as exc:
            raise OutOfDistribution(mid, str(exc)) from None
        zm = self.zoo_model(task)
        card = zm.card
        feeds: dict[str, np.ndarray] = {}
        target_pixel = None
        if task == "wpp":
            if (target is None) == (path is None):
                raise InputError("wpp: give exactly one of a target pixel or a wedge-path number")
            target_pixel = as_array("target", target, shape=(2,)) if target is not None else self.wedge_target(img, dep, path)
            if np.any(target_pixel < 0) or np.any(target_pixel >= preprocess.IMAGE_SIZE):
                raise InputError(f"target: pixel {target_pixel.tolist()} is outside the 256x256 image")
            small = preprocess.draw_target(preprocess.resize_image(img), target_pixel)
            feeds["image"] = preprocess.image_tensor(small)
            feeds["target"] = preprocess.target_tensor(target_pixel)
        else:
            if target is not None or path is not None:
                raise InputError("rtp: --target and --path apply to the wpp task only")
            feeds["image"] = preprocess.image_tensor(img)
        names = set(zm.input_names)
        if "points" in names:
            feeds["points"] = preprocess.point_cloud(dep, intr, self.extrinsics(task))[None]
        if "start" in names:
            if start_state is not None:
                s0 = as_array("start_state", start_state, shape=(7,))
            else:
                s0 = HOME.copy() if task == "rtp" else self.nipple_contact_state(img, dep)
            feeds["start"] = s0[None].astype(np.float32)
        out = zm.run(**feeds)
        score = float(out["ood_score"][0])
        threshold = float(card["ood"]["threshold"])
        if not np.isfinite(score) or score > threshold:
            raise OutOfDistribution(
                mid, f"image reconstruction error {score:.5f} > threshold {threshold:.5f}", score, threshold
            )
        cfg = ProMPConfig.from_dict(card["promp"]) if "promp" in card else ProMPConfig.for_task(task)
        raw = np.asarray(out["trajectory"][0], dtype=float)
        weights = np.asarray(out["weights"][0], dtype=float) if "weights" in out else trajectory_to_weights(raw, cfg)
        return Inference(
            task=task,
            model_id=mid,
            card=card,
            image=img,
            depth=dep,
            promp=cfg,
            raw_trajectory=raw,
            weights=weights,
            ood_score=score,
            ood_threshold=threshold,
            target_pixel=target_pixel,
        )

    def wpp_start_state(self, inf: "Inference", scene: object | None = None) -> np.ndarray:
        """Where a wedge path starts: the model's first sample pressed onto the measured skin.

        :func:`deepmp_edge.planning.surface.contact_state` at the model's first contact point, in its own
        wrist orientation (the skin near the apex curves by about 20 degrees over 1 cm, so a start
        taken elsewhere, e.g. at the detected nipple, would twist the wrist at once). The robot
        is expected there before a wedge path; the exam's transfer segments bring it there.
        """
        from deepmp_edge.planning.surface import contact_state

        scn = scene if scene is not None else self.scene(inf.depth, "wpp")
        p0, _ = forward_kinematics(inf.raw_trajectory[0])
        return contact_state(inf.raw_trajectory[0], p0[:2], scn)

    def plan(
        self,
        image: np.ndarray,
        depth: np.ndarray,
        task: str = "rtp",
        target: np.ndarray | None = None,
        path: int | None = None,
        start_state: np.ndarray | None = None,
        scene: object | None = None,
    ) -> Plan:
        """Plan one segment from an RGB-D frame taken at the home pose.

        Parameters
        ----------
        image : array, shape (H, W, 3), uint8 RGB at the camera's resolution
        depth : array, shape (H, W), float metres or uint16 millimetres
        task : 'rtp' (home -> nipple) or 'wpp' (nipple -> phantom edge)
        target : array (2,), WPP target pixel (u, v) in the 256x256 network image
        path : int, WPP wedge-path number 1-7 (target relative to the detected nipple)
        start_state : array (7,), the robot's current joints (default: HOME for RTP; for WPP the
            contact pose at the detected nipple on the model's wrist branch, see
            :meth:`wpp_start_state`)
        scene : safety.Scene, optional (default: built from ``depth``)

        Raises
        ------
        InputError : bad input
        OutOfDistribution : no phantom-shaped object in the depth, or the image is unlike the
            training images
        SurfaceRefusal : a WPP path would need a larger correction onto the skin than allowed
        safety.PlanRefused : the safety stage refused (report attached)
        """
        inf = self.infer(image, depth, task, target, path, start_state)
        scn = scene if scene is not None else self.scene(inf.depth, task)
        if start_state is not None:
            start = as_array("start_state", start_state, shape=(7,))
        else:
            start = HOME.copy() if task == "rtp" else self.wpp_start_state(inf, scn)
        return self.plan_inference(inf, start, scn)

    def plan_inference(self, inf: "Inference", start: np.ndarray, scene: object | None = None) -> Plan:
        """The safety stage (and, for WPP, surface following) on a model's inference."""
        from deepmp_edge import safety

        from deepmp_edge.sim.demonstrations import WPP_END_HEIGHT
        from deepmp_edge.planning.surface import follow_surface

        scn = scene if scene is not None else self.scene(inf.depth, inf.task)
        cov = np.asarray(inf.card["residual_cov"], dtype=float)
        motion = inf.weights
        correction = None
        if inf.task == "wpp":
            surf = follow_surface(inf.raw_trajectory, start, scn, min_height=WPP_END_HEIGHT)
            correction = surf.correction
            if correction > MAX_SURFACE_CORRECTION:
                raise SurfaceRefusal(inf.model_id, correction)
            motion = surf.q
        safe = safety.make_safe(motion, start, scn, inf.task, self.safety_config, promp_config=inf.promp, weight_cov=cov)
        contact, _ = forward_kinematics(safe.q[-1])
        return Plan(
            task=inf.task,
            model_id=inf.model_id,
            sha256=inf.card["sha256"],
            safe=safe,
            weights=inf.weights,
            weight_cov=cov,
            promp=inf.promp,
            raw_trajectory=inf.raw_trajectory,
            ood_score=inf.ood_score,
            ood_threshold=inf.ood_threshold,
            target_pixel=inf.target_pixel,
            contact_end=contact,
            surface_correction=correction,
        )
