"""The values that flow through the planner: a frame, what it shows, a model's prediction, a plan.

``Frame`` -> ``Perception`` -> ``Prediction`` -> ``Plan`` (see :mod:`deepmp_edge.planning.planner`),
plus the planner's own refusals.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from deepmp_edge import safety
from deepmp_edge.core.camera import Intrinsics
from deepmp_edge.core.errors import Refusal
from deepmp_edge.core.promp import ProMPConfig
from deepmp_edge.planning import surface
from deepmp_edge.planning.perception import Detection, PhantomShape
from deepmp_edge.planning.relief import Relief
from deepmp_edge.safety.skin import HoleSkin
from deepmp_edge.safety.scene import CameraCorrection
from deepmp_edge.safety.task import TaskGoal

__all__ = ["OutOfDistribution", "ConditioningRefusal", "SurfaceRefusal", "Frame", "Perception", "ModelCard",
           "Prediction", "Plan"]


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
    camera : CameraCorrection or None, how the camera pose was corrected against the table
        (``frame.extrinsics`` is the corrected pose)
    relief : Relief or None, the skin around the nipple at the depth's full resolution
        (:mod:`deepmp_edge.planning.relief`; wedges take their first centimetre from it)
    hole_skin : safety.skin.HoleSkin or None, the skin under the dome from its valid depth
        pixels only (local plane fits, :func:`deepmp_edge.safety.skin.hole_skin`): where the
        scene, whose holes are filled towards the camera, reads the skin higher, a wedge's
        contacts follow it and the task checks judge them on it
    """

    frame: Frame
    scene: object
    shape: PhantomShape
    nipple: Detection
    nipple_contact: surface.Contact
    yaw: float
    camera: CameraCorrection | None = None
    relief: Relief | None = None
    hole_skin: HoleSkin | None = None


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


