"""The planner's refusal chain on a frame, as the product runs it, for the benchmarks.

``Planner.perceive`` refuses a frame, in this order: no table (:func:`deepmp_edge.safety.scene.level_camera`),
a camera further off its calibration than the planner corrects (``camera``), no phantom-shaped
object (``phantom``: :func:`deepmp_edge.planning.perception.check_phantom`), an image that does not
show the depth's scene (``consistency``: :mod:`deepmp_edge.planning.consistency`), no nipple or
no collision scene (``nipple``, ``scene``), then the frame-level OOD gate (``frame gate``:
:mod:`deepmp_edge.io.frame_gate`). A raw (unconditioned) prediction is refused next when the camera
is tilted or offset beyond the training frames' (``camera domain``:
:mod:`deepmp_edge.planning.camera_domain`, ``Planner.plan(conditioning=False)``).
:func:`frame_verdict` calls ``Planner.perceive`` itself (and the camera-domain check with
``raw=True``) and names the stage that refused; the model's own autoencoder gate
(``Planner.predict``) is per model and is applied by the caller.

:func:`chain_summary` counts the refusals per stage with Wilson 95 % intervals, and the share
refused by the consistency check or the frame gate (the two statistical checks an in-domain
frame should pass: issue 10's false refusals).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from deepmp_edge.bench import stats
from deepmp_edge.core.errors import Refusal
from deepmp_edge.core.frame_ood import PARTS
from deepmp_edge.core.validate import InputError
from deepmp_edge.io.frame_gate import FrameOutOfDistribution
from deepmp_edge.planning.camera_domain import CameraOutOfDomain, check_camera_domain
from deepmp_edge.planning.consistency import InconsistentFrame
from deepmp_edge.planning.values import OutOfDistribution
from deepmp_edge.safety.scene import level_camera

__all__ = ["STAGES", "Verdict", "frame_verdict", "chain_summary"]

#: The refusing stages of ``Planner.perceive``, in the order it applies them, then the raw
#: networks' camera-domain check (``Planner.plan(conditioning=False)``).
STAGES = ("table", "camera", "phantom", "consistency", "nipple", "scene", "frame gate", "camera domain")


@dataclass(frozen=True)
class Verdict:
    """What the planner's perception chain made of one frame.

    Attributes
    ----------
    stage : str or None, the refusing stage (:data:`STAGES`), None when the frame is accepted
    reason : str, the refusal's one-line message ('' when accepted)
    parts : array, shape (3,), the frame gate's statistics over their training medians
        (:data:`deepmp_edge.core.frame_ood.PARTS`; computed on every frame, also those refused earlier)
    tilt, offset : float, the camera correction against the table (rad, m: what
        :func:`deepmp_edge.safety.scene.level_camera` measures first; NaN without a table)
    """

    stage: str | None
    reason: str
    parts: np.ndarray
    tilt: float = float("nan")
    offset: float = float("nan")

    @property
    def accepted(self) -> bool:
        return self.stage is None

    @property
    def gate_score(self) -> float:
        return float(np.max(self.parts))


def _stage_of(exc: Exception) -> str:
    if isinstance(exc, FrameOutOfDistribution):
        return "frame gate"
    if isinstance(exc, CameraOutOfDomain):
        return "camera domain"
    if isinstance(exc, InconsistentFrame):
        return "consistency"
    msg = exc.reason if isinstance(exc, OutOfDistribution) else str(exc)
    if msg.startswith("camera:"):
        return "camera"
    if msg.startswith("no phantom in view"):
        return "phantom"
    if "table in view" in msg:
        return "table"
    if isinstance(exc, OutOfDistribution):
        return "nipple"
    return "scene"


def frame_verdict(planner, rgb: np.ndarray, depth: np.ndarray, task: str = "rtp", raw: bool = False) -> Verdict:
    """``planner.perceive`` on one RGB-D frame (the planner's camera), and the stage that refused.

    Parameters
    ----------
    planner : :class:`deepmp_edge.planning.planner.Planner`
    rgb : array, shape (H, W, 3), uint8; depth : array, shape (H, W), metres
    raw : also the raw networks' camera-domain check (:func:`~deepmp_edge.planning.camera_domain.check_camera_domain`),
        as ``Planner.plan(conditioning=False)`` applies it: the chain for a raw prediction
    """
    parts = planner.frame_gate().parts(rgb, depth)
    frame = planner.frame(rgb, depth, task)
    try:
        cam = level_camera(frame.depth, frame.intrinsics, frame.extrinsics)
        tilt, offset = float(cam.tilt), float(cam.offset)
    except InputError:
        tilt = offset = float("nan")
    try:
        perception = planner.perceive(frame, task)
        if raw:
            check_camera_domain(perception.camera, planner.model_id(task))
    except (Refusal, InputError) as exc:
        return Verdict(_stage_of(exc), str(exc).splitlines()[0], parts, tilt, offset)
    return Verdict(None, "", parts, tilt, offset)


def chain_summary(verdicts: list[Verdict], threshold: float | None = None) -> dict:
    """Refusals per stage and overall, with Wilson 95 % intervals.

    Parameters
    ----------
    threshold : the frame gate's threshold: also count the frames whose gate score is above it
        whatever an earlier stage said (``gate_any``)

    Returns
    -------
    dict: ``n``; ``refused`` (any stage); ``by_stage`` {stage: proportion}; ``consistency_or_gate``
    (refused by the consistency check or the frame gate); ``gate_any``; ``gate_part``
    {part: count} of the frame gate's refusals (the part with the largest ratio).
    """
    n = len(verdicts)
    st = [v.stage for v in verdicts]
    by = {s: stats.proportion_ci(sum(x == s for x in st), n) for s in STAGES if any(x == s for x in st)}
    gate_parts: dict[str, int] = {}
    for v in verdicts:
        if v.stage == "frame gate":
            p = PARTS[int(np.argmax(v.parts))]
            gate_parts[p] = gate_parts.get(p, 0) + 1
    return {"n": n, "refused": stats.proportion_ci(sum(x is not None for x in st), n), "by_stage": by,
            "consistency_or_gate": stats.proportion_ci(sum(x in ("consistency", "frame gate") for x in st), n),
            "gate_any": None if threshold is None else stats.proportion_ci(
                sum(v.gate_score > threshold for v in verdicts), n),
            "gate_part": gate_parts}
