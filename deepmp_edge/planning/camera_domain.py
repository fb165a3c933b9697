"""The raw networks' camera domain: refuse an unconditioned prediction from a tilted camera.

The planner measures the camera against the table it sees
(:func:`deepmp_edge.safety.scene.level_camera`: a tilt and a vertical offset) and corrects its own
geometry for up to ``PlanningConfig.max_camera_tilt`` (2.9 deg) and ``max_camera_offset`` (20 mm);
a conditioned plan is bent onto that corrected geometry. A raw network (the paper's pure-model
setting, ``conditioning=False``) reads the image as it was taken: it has only seen cameras within
the training domain's pose jitter, and its end contact moves 20-27 mm for a 2.25 deg tilt
(issue 11, ``benchmarks/results/accuracy-shift-calibration.md``). So a raw prediction is refused
when the measured tilt or offset is outside what the training frames contain.

The bound is derived, not tuned to held-out frames (:meth:`CameraDomain.from_ranges`):

- the training domain (``deepmp_edge.sim.domain.DOMAINS['train']``) draws the camera's pose
  error as a systematic calibration error (zero there) plus a per-frame jitter, normal with sd
  ``jitter_rot_deg`` about each camera axis and ``jitter_trans`` along each; the tilt is the
  jitter's two components across the table normal (isotropic, so Rayleigh-distributed in
  magnitude) and the vertical offset its one component along it;
- the measurement adds its own error, measured on the 545 training frames of ``data/rtp-rgbd``
  against each frame's true pose: 0.0195 / 0.0155 deg sd per tilt component and 0.048 mm RMS in
  offset (``TILT_ERROR_SD_DEG``, ``OFFSET_ERROR_SD``);
- the bound is the calibration range's edge plus the quantile of jitter + measurement error at a
  false-refusal rate of ``false_refusal`` per frame (half to the tilt, half to the offset).

With the defaults (1e-4 per frame): tilt 0.895 deg (4.45 sd), offset 4.06 mm (4.06 sd). The
training frames measure at most 0.652 deg and 3.4 mm (545 frames).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from statistics import NormalDist

import numpy as np

from deepmp_edge.planning.values import OutOfDistribution

__all__ = ["CameraDomain", "CameraOutOfDomain", "TRAINING_CAMERA", "camera_domain_reason", "check_camera_domain",
           "TRAIN_JITTER_ROT_DEG", "TRAIN_JITTER_TRANS", "TILT_ERROR_SD_DEG", "OFFSET_ERROR_SD"]

#: ``DOMAINS['train'].jitter_rot_deg`` and ``.jitter_trans`` (deg, m; sd per camera axis). The
#: planning layer does not import the simulator; tests hold these equal to it.
TRAIN_JITTER_ROT_DEG = 0.2
TRAIN_JITTER_TRANS = 0.001
#: :func:`~deepmp_edge.safety.scene.level_camera`'s own error on training frames (545 frames of
#: ``data/rtp-rgbd``, measured against each frame's true pose): sd per tilt component (deg;
#: measured 0.0195 and 0.0155, rounded up) and the offset's RMS error (m; measured 4.8e-5).
TILT_ERROR_SD_DEG = 0.02
OFFSET_ERROR_SD = 5e-5


@dataclass(frozen=True)
class CameraDomain:
    """The camera poses a raw network was trained on, as the planner measures them.

    Attributes
    ----------
    max_tilt : float, rad; the largest measured tilt of the table (:attr:`CameraCorrection.tilt`)
    max_offset : float, m; the largest measured vertical offset, either sign
    false_refusal : float, the per-frame false-refusal rate the bounds were derived for (recorded)
    """

    max_tilt: float
    max_offset: float
    false_refusal: float = float("nan")

    def __post_init__(self) -> None:
        if not (self.max_tilt > 0 and self.max_offset > 0):
            raise ValueError(f"CameraDomain: bounds must be > 0, got {self.max_tilt}, {self.max_offset}")

    @classmethod
    def from_ranges(cls, jitter_rot_deg: float, jitter_trans: float, calib_rot_deg: float = 0.0,
                    calib_trans: float = 0.0, tilt_error_sd_deg: float = TILT_ERROR_SD_DEG,
                    offset_error_sd: float = OFFSET_ERROR_SD, false_refusal: float = 1e-4) -> "CameraDomain":
        """The bounds of a domain's camera (see the module docstring).

        Parameters
        ----------
        jitter_rot_deg, jitter_trans : per-frame pose jitter, sd per camera axis (deg, m)
        calib_rot_deg, calib_trans : the largest systematic calibration error of the domain (deg, m)
        tilt_error_sd_deg, offset_error_sd : the measurement's error (deg per tilt component, m)
        false_refusal : per-frame rate of refusing a frame of the domain, in (0, 1)

        The tilt vector is normal with sd ``s = hypot(jitter_rot_deg, tilt_error_sd_deg)`` per
        component around the calibration error, so P(|tilt - calib| > b) = exp(-b^2 / 2 s^2);
        the offset is normal with sd ``hypot(jitter_trans, offset_error_sd)``, two-sided.
        """
        if not 0.0 < false_refusal < 1.0:
            raise ValueError(f"false_refusal: expected in (0, 1), got {false_refusal}")
        half = false_refusal / 2.0
        s_tilt = math.radians(math.hypot(jitter_rot_deg, tilt_error_sd_deg))
        s_off = math.hypot(jitter_trans, offset_error_sd)
        tilt = math.radians(calib_rot_deg) + s_tilt * math.sqrt(-2.0 * math.log(half))
        offset = calib_trans + s_off * NormalDist().inv_cdf(1.0 - half / 2.0)
        return cls(max_tilt=tilt, max_offset=offset, false_refusal=false_refusal)


#: The zoo's raw networks' camera domain: generator 2's training domain.
TRAINING_CAMERA = CameraDomain.from_ranges(TRAIN_JITTER_ROT_DEG, TRAIN_JITTER_TRANS)


class CameraOutOfDomain(OutOfDistribution):
    """A raw (unconditioned) prediction refused: the camera, measured against the table, is tilted
    or offset beyond the training frames' (the network reads the image as taken)."""


def camera_domain_reason(tilt: float, offset: float, domain: CameraDomain = TRAINING_CAMERA) -> str | None:
    """Why a raw network may not read a frame with this camera, or None when it may.

    Parameters
    ----------
    tilt : float, rad, >= 0; offset : float, m (the planner's :class:`CameraCorrection`)
    domain : the network's camera domain (default :data:`TRAINING_CAMERA`)

    Returns
    -------
    str (one line) or None. NaN (no measurement) is outside.
    """
    t, o = float(tilt), float(offset)
    if np.isfinite(t) and np.isfinite(o) and t <= domain.max_tilt and abs(o) <= domain.max_offset:
        return None
    return (f"camera domain: the table is {np.degrees(t):.2f} deg and {1000 * o:+.1f} mm off the calibrated camera pose; "
            f"the raw network was trained within {np.degrees(domain.max_tilt):.2f} deg and {1000 * domain.max_offset:.1f} mm"
            f" (plan with conditioning, which corrects it, or recalibrate the camera)")


def check_camera_domain(camera, model_id: str, domain: CameraDomain = TRAINING_CAMERA) -> None:
    """Raise :class:`CameraOutOfDomain` when :func:`camera_domain_reason` gives a reason.

    Parameters
    ----------
    camera : :class:`deepmp_edge.safety.scene.CameraCorrection` (``Perception.camera``): ``tilt`` rad, ``offset`` m
    model_id : the zoo model that would read the frame (named in the message)
    """
    nan = float("nan")  # no measurement (a Perception built without one) is outside
    tilt, offset = (nan, nan) if camera is None else (camera.tilt, camera.offset)
    reason = camera_domain_reason(tilt, offset, domain)
    if reason is not None:
        raise CameraOutOfDomain(model_id, reason)
