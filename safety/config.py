"""The one configuration of the motion-safety stage: margins, scale factors, speed caps, limits.

Defaults live in ``safety/defaults.json`` (shipped with the package); :meth:`SafetyConfig.load`
reads it, or another file with the same keys, and every :class:`~deepmp_edge.safety.report.SafetyReport`
records :meth:`SafetyConfig.to_dict` so a plan can always be traced to the numbers that passed it.

Units are SI (metres, seconds, radians). Joint limits themselves are never configured here: they
come only from :func:`deepmp_edge.core.robot.load_panda` (URDF position/velocity, Franka's
acceleration/jerk).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

from deepmp_edge.core.validate import InputError

__all__ = ["SafetyConfig", "DEFAULTS_PATH"]

DEFAULTS_PATH = Path(__file__).with_name("defaults.json")


@dataclass(frozen=True)
class SafetyConfig:
    """Margins and limits of the six safety stages (see ``safety/pipeline.py``).

    Attributes
    ----------
    position_margin : float
        rad. Stage 2 keeps every joint this far inside its URDF position limits on the projection
        grid; the stated inter-grid excursion bound must stay below it.
    projection_grid : int
        Phase points on which stage 2 constrains positions (doubled until the excursion bound
        between grid points is below half the margin).
    max_projection_correction : float
        rad. Largest joint change the projection may make anywhere on the trajectory; a larger
        one means the model's output is not to be trusted and the plan is refused.
    max_start_deviation : float
        rad. Largest gap between the predicted q(0) and the robot's state that conditioning may
        close (max over joints); larger is refused.
    prior_std : float
        rad. Standard deviation of the isotropic weight prior used for conditioning on q(0) when
        no model-card covariance is given.
    check_step : float
        m. Stage 3 poses the robot often enough that no point of any link moves more than this
        between two checks (on the ProMP curve, measured on a 4x finer phase grid).
    clearance_table, clearance_table_tool : float
        m. Minimum height above the table of the arm links (link1..link7) and of the tool
        (hand and fingers). ``panda_link0`` stands on the table and is exempt.
    clearance_phantom, clearance_phantom_tool : float
        m. Minimum distance from the phantom of the arm links (link0..link7) and of the hand and
        right finger. The tactile finger (left finger and its patch) may touch.
    indentation_limit : float
        m. Deepest any point of the tactile finger may be below the phantom surface (vertical).
    wpp_max_lift : float
        m. WPP: highest the contact point may be above the surface along the whole path.
    rtp_contact_window : float
        RTP: the tactile finger may touch the phantom only in this final fraction of the phase.
    velocity_scale, acceleration_scale : float
        Fractions of Franka's joint velocity and acceleration limits given to TOPP-RA.
    free_speed, approach_speed : float
        m/s. Contact-point speed caps: free motion, and within ``approach_distance`` of the
        phantom surface or in contact.
    approach_distance : float
        m. Vertical gap to the phantom below which the approach speed applies.
    speed_cap_factor : float
        TOPP-RA is given the Cartesian caps times this factor, leaving room for the jerk filter.
    retime_grid : int
        TOPP-RA grid points.
    filter_window : float
        s. Width of each of the two moving-average filters applied to the time law s(t): they
        bring velocity and acceleration to zero at both ends and bound the jerk.
    max_duration : float
        s. Longest plan accepted.
    retime_attempts : int
        Retiming retries, each halving the scale factors, before a RetimingRefusal.
    start_tolerance : float
        rad. Largest allowed gap between the first plan point and the start state.
    verify_step : float
        m. Stage 6 checks collisions at 1 kHz samples spaced so that no robot point moves more
        than this (a configuration-independent bound from the kinematic chain).
    max_plan_points, max_plan_bytes : int
        ``verify-plan`` (the last gate) refuses a file with more points, or larger, than this.
    derivative_tolerance : float
        ``verify-plan``: largest gap between a file's written velocities (accelerations) and the
        central finite differences of its positions (velocities), as a fraction of Franka's limit.
    task_goal_tolerance : float
        m. Task check: an RTP must end with the contact point this close to its goal (the
        measured nipple pressed into the skin); a wedge must start this close to the nipple.
    task_indentation_min : float
        m. Task check: the patch counts as in contact where it is at least this deep along the
        skin normal (and at most ``indentation_limit``).
    task_contact_fraction : float
        Task check: share of a wedge's length (and of an RTP's final sample) in contact.
    task_end_tolerance : float
        m. Task check: a wedge ends this close to its target on the skin.
    task_lateral_tolerance : float
        m. Task check: a wedge stays this close (plan view) to the straight nipple-to-target line.
    task_min_length_fraction : float
        Task check: a wedge covers at least this share of the nipple-to-target distance.
    task_min_wedge_separation : float
        rad. Task check of an exam: any two wedges' directions differ by at least this.
    rehearsal_force_limit : float
        N. Rehearsal (``deepmp-edge rehearse``): largest force of the skin on the tactile patch
        in any case of the robustness sweep (justified in ``deepmp_edge/rehearsal/config.py``).
    contact_mode_distance : float
        m. The controller the robot must run: its contact mode wherever the planned contact point
        is over the phantom and less than this above the depth's skin (elsewhere joint impedance).
    contact_normal_stiffness, contact_normal_damping : float
        N/m, N s/m. Contact mode: the only stiffness and damping along the tactile finger's axis
        (the joint impedance is taken out of that direction); bounds the force under a skin error.
    contact_force_saturation : float
        N. Contact mode: the controller's force along the finger axis is clipped to this.
    contact_feedforward : float
        Contact mode: share of the planned motion's inverse dynamics (without gravity) fed forward.
    """

    position_margin: float = 0.02
    projection_grid: int = 300
    max_projection_correction: float = 0.15
    max_start_deviation: float = 0.3
    prior_std: float = 0.1
    check_step: float = 0.005
    clearance_table: float = 0.02
    clearance_table_tool: float = 0.01
    clearance_phantom: float = 0.02
    clearance_phantom_tool: float = 0.004
    indentation_limit: float = 0.008
    wpp_max_lift: float = 0.015
    rtp_contact_window: float = 0.2
    velocity_scale: float = 0.5
    acceleration_scale: float = 0.5
    free_speed: float = 0.25
    approach_speed: float = 0.03
    approach_distance: float = 0.03
    speed_cap_factor: float = 0.8
    retime_grid: int = 150
    filter_window: float = 0.015
    max_duration: float = 30.0
    retime_attempts: int = 3
    start_tolerance: float = 1e-6
    verify_step: float = 0.01
    max_plan_points: int = 200_000
    max_plan_bytes: int = 128 * 2**20
    derivative_tolerance: float = 0.01
    task_goal_tolerance: float = 0.004
    task_indentation_min: float = 0.0005
    task_contact_fraction: float = 0.9
    task_end_tolerance: float = 0.010
    task_lateral_tolerance: float = 0.010
    task_min_length_fraction: float = 0.8
    task_min_wedge_separation: float = 0.5
    rehearsal_force_limit: float = 15.0
    contact_mode_distance: float = 0.03
    contact_normal_stiffness: float = 600.0
    contact_normal_damping: float = 50.0
    contact_force_saturation: float = 10.0
    contact_feedforward: float = 1.0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"SafetyConfig.{f.name}: expected a finite number, got {v!r}")
        positive = [f.name for f in fields(self) if f.name not in ("indentation_limit",)]
        for name in positive:
            if getattr(self, name) <= 0:
                raise ValueError(f"SafetyConfig.{name}: expected > 0, got {getattr(self, name)}")
        if self.indentation_limit < 0:
            raise ValueError(f"SafetyConfig.indentation_limit: expected >= 0, got {self.indentation_limit}")
        for name in ("velocity_scale", "acceleration_scale", "speed_cap_factor", "rtp_contact_window",
                     "task_contact_fraction", "task_min_length_fraction", "contact_feedforward"):
            if getattr(self, name) > 1:
                raise ValueError(f"SafetyConfig.{name}: expected <= 1, got {getattr(self, name)}")
        if self.approach_speed > self.free_speed:
            raise ValueError("SafetyConfig.approach_speed: expected <= free_speed")
        for name in ("projection_grid", "retime_grid", "retime_attempts", "max_plan_points", "max_plan_bytes"):
            if int(getattr(self, name)) != getattr(self, name):
                raise ValueError(f"SafetyConfig.{name}: expected an integer, got {getattr(self, name)}")
            object.__setattr__(self, name, int(getattr(self, name)))

    @classmethod
    def load(cls, path: str | Path | None = None) -> "SafetyConfig":
        """Read a config file (JSON object with any subset of the fields; the rest default).

        Parameters
        ----------
        path : path, optional
            Defaults to ``safety/defaults.json``.
        """
        p = Path(path) if path is not None else DEFAULTS_PATH
        if not p.is_file():
            raise InputError(f"safety config file not found: {p}")
        try:
            d = json.loads(p.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise InputError(f"{p}: not valid JSON ({exc})") from None
        if not isinstance(d, dict):
            raise InputError(f"{p}: expected a JSON object")
        try:
            return cls.from_dict(d)
        except (TypeError, ValueError) as exc:
            raise InputError(f"{p}: {exc}") from None

    @classmethod
    def from_dict(cls, d: dict) -> "SafetyConfig":
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"SafetyConfig: unknown field(s) {sorted(unknown)}")
        return cls(**d)

    def to_dict(self) -> dict:
        return asdict(self)

    def with_(self, **changes: object) -> "SafetyConfig":
        return replace(self, **changes)
