"""What the rehearsal assumes about the phantom and the controller, and what it accepts.

Silicone stiffness
------------------
The phantom is cast silicone. Its Young's modulus ``E`` is taken as the 100 % tensile modulus
of the manufacturer's technical bulletins (Smooth-On, "Ecoflex Series" and "Dragon Skin Series"
technical bulletins: Ecoflex 00-10 8 psi, 00-30 10 psi, 00-50 12 psi; Dragon Skin 10 22 psi,
20 49 psi, 30 86 psi; 1 psi = 6.895 kPa). A secant modulus at 100 % strain is a coarse stand-in
for the small-strain modulus (published indentation and tensile tests of Ecoflex 00-30 give
roughly 50-130 kPa); the robustness sweep scales it by 0.5..2 for that reason.

The patch pressing on the skin is a rigid flat punch on an elastic half-space (Boussinesq; K. L.
Johnson, *Contact Mechanics*, Cambridge 1985, section 3.8): the normal force is linear in the
indentation ``delta``,

.. math:: F = K \\delta, \\qquad K = \\frac{2 a E}{1 - \\nu^2},

with ``a`` the radius of the circle of the patch's area (the 20 x 24 mm patch face of
:data:`deepmp_edge.safety.robot_geometry.PATCH_HALF`: a = 12.4 mm) and ``nu`` = 0.49 (silicone
is nearly incompressible). Ecoflex 00-30 gives K = 2.25 N/mm, Dragon Skin 10 4.96 N/mm. The
half-space ignores the phantom's finite thickness on the rigid table (which stiffens it) and
the curvature of the skin (which softens the contact at first touch); the sweep covers both.

Acceptance (:class:`RehearsalConfig`)
-------------------------------------
* Patch force (the magnitude of the net contact force of the skin on the tactile finger, normal
  and friction): at most ``rehearsal_force_limit`` = 15 N in every sweep case. ISO/TS 15066:2016
  (Annex A, Table A.2) allows 140 N quasi-static (280 N transient) on the chest: a ceiling for the
  pain onset of adults, not a palpation target. In a sensor-enabled study of clinical breast
  examination, 553 physicians who palpated with less than about 10 N found the superficial masses
  of the models and missed the deep ones (Laufer, Cohen, Kwan et al., "Sensor technology in
  assessments of clinical skill", N Engl J Med 372:784-786, 2015): 10 N is firm clinical
  palpation. The robot palpates a silicone phantom's surface with a tactile patch, so the
  controller clips its push along the finger axis at 10 N (``contact_force_saturation``) and the
  rule allows 15 N, 1.5 times firm clinical palpation and about a tenth of the ISO ceiling: the
  margin above the clip covers friction (up to 1.12 times the normal force at mu = 0.5) and
  transients; a plan that hits the skin at speed, or a controller stiffer than recorded, exceeds it.
* Contact controller (``contact_normal_stiffness`` 600 N/m, ``contact_normal_damping`` 50 N s/m,
  see :mod:`deepmp_edge.rehearsal.model`): 600 N/m lies between franka_ros' Cartesian impedance
  example (200 N/m, at most 400; ``compliance_param.cfg``) and libfranka's default Cartesian
  stiffness (3000 N/m). In series with the silicone (Ecoflex 00-30: 2.25 N/mm, x0.5..x2) it gives
  470 N/m (375-530 N/m): the planner's 3 mm indentation presses about 1.4 N statically, and a
  skin 3 mm higher than the depth adds at most 1.8 N; the clip bounds anything larger. The damping
  is 0.7 of critical for 2 kg, the arm's apparent mass along the finger axis at the exam postures.
* No contact on any link other than the tactile finger (patch and left finger), and no contact of
  the tactile finger with the table.
* Tracking: the joint impedance follows the 1 kHz plan within ``tracking_joint`` = 0.03 rad on
  every joint and ``tracking_patch`` = 10 mm at the contact point. The planner's reach, retimed
  to the safety stage's 0.25 m/s free-motion cap, lags by at most 0.008 rad / 6 mm (measured on
  simulated scenes), so the bound leaves room for a plan that is fast but feasible and refuses one
  the controller cannot follow. In contact mode the controller is meant to give way along the
  finger axis (that is what bounds the force), so there the contact point's error is measured
  without its yield (the finger short of the planned depth along its axis): going deeper than
  planned, or off the planned path across the axis, still counts; the yield itself is reported
  (``peak_yield``). Joint errors are judged in contact mode too, without their component along
  the soft direction w (the yield): the deflection of the other directions by the contact force
  (K^-1 J^T F) counts, because it moves the links off the geometry the safety stage verified.
* Torque: no joint torque (controller plus gravity compensation) above ``torque_fraction`` of
  Franka's limits [87, 87, 87, 87, 12, 12, 12] Nm (docs/facts.md section 5); the simulated
  controller saturates at the limits themselves.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np

from deepmp_edge.core.errors import InputError
from deepmp_edge.safety.config import SafetyConfig

__all__ = ["RehearsalConfig", "FROM_SAFETY", "SILICONES", "TORQUE_LIMITS", "PATCH_RADIUS", "POISSON", "silicone_modulus",
           "patch_stiffness"]

PSI = 6894.76
#: Young's modulus (Pa) of the phantom silicones: the 100 % modulus of the technical bulletins.
SILICONES = {
    "ecoflex-0010": 8 * PSI,
    "ecoflex-0030": 10 * PSI,
    "ecoflex-0050": 12 * PSI,
    "dragonskin-10": 22 * PSI,
    "dragonskin-20": 49 * PSI,
    "dragonskin-30": 86 * PSI,
}
#: Franka Panda joint torque limits, Nm (docs/facts.md section 5).
TORQUE_LIMITS = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])
#: Radius of the circle with the area of the 20 x 24 mm patch face, m.
PATCH_RADIUS = float(np.sqrt(0.020 * 0.024 / np.pi))
#: Poisson's ratio of silicone (nearly incompressible).
POISSON = 0.49


def silicone_modulus(stiffness: str | float) -> float:
    """Young's modulus in Pa from a silicone name (:data:`SILICONES`) or a number in kPa."""
    if isinstance(stiffness, str):
        key = stiffness.strip().lower()
        if key in SILICONES:
            return float(SILICONES[key])
        try:
            value = float(key)
        except ValueError:
            raise InputError(
                f"stiffness: expected a silicone ({', '.join(SILICONES)}) or a modulus in kPa, got {stiffness!r}"
            ) from None
    else:
        value = float(stiffness)
    if not np.isfinite(value) or not 1.0 <= value <= 10_000.0:
        raise InputError(f"stiffness: expected a modulus between 1 and 10000 kPa, got {value}")
    return value * 1000.0


def patch_stiffness(modulus: float, radius: float = PATCH_RADIUS, poisson: float = POISSON) -> float:
    """Flat-punch normal stiffness K = 2 a E / (1 - nu^2), N/m, of a patch on a silicone half-space."""
    return 2.0 * radius * float(modulus) / (1.0 - poisson**2)


_SAFETY = SafetyConfig()
#: RehearsalConfig field <- SafetyConfig field: what the plan file records of the controller the
#: robot has to run and of the force limit (``safety_report.config``), read back by the rehearsal.
FROM_SAFETY = {
    "force_limit": "rehearsal_force_limit",
    "contact_distance": "contact_mode_distance",
    "contact_stiffness": "contact_normal_stiffness",
    "contact_damping": "contact_normal_damping",
    "contact_force_saturation": "contact_force_saturation",
    "contact_feedforward": "contact_feedforward",
}


@dataclass(frozen=True)
class RehearsalConfig:
    """Phantom, controller and acceptance numbers of a rehearsal (recorded in every report).

    The force limit and the contact controller's numbers come from the safety config
    (:data:`FROM_SAFETY`; a plan file records them, :meth:`from_safety` reads them back); the
    rest describes the simulated robot, phantom and the other rules.

    Attributes
    ----------
    force_limit : float
        N. Largest force of the skin on the tactile patch (see the module docstring).
    contact_threshold : float
        N. A link counts as touching when its net contact force exceeds this.
    tracking_joint : float
        rad. Largest joint tracking error (in contact mode: without the designed yield).
    tracking_patch : float
        m. Largest contact-point position error (in contact mode: its part across the finger
        axis, and how much deeper than planned the finger goes).
    torque_fraction : float
        Largest joint torque as a fraction of Franka's limits.
    stiffness : str
        Default silicone (a key of :data:`SILICONES`).
    friction : float
        Coulomb friction between the patch and the skin (silicone on silicone, lubricated).
    damping_time : float
        s. The skin's viscous damping as a time constant: damping = stiffness * damping_time.
    kp, kd : tuple of 7 floats
        Joint impedance gains, Nm/rad and Nm s/rad (franka_ros joint_impedance_example).
    armature : float
        kg m^2. Reflected rotor inertia added to every joint (as in MuJoCo Menagerie's Panda).
    settle : float
        s. Hold at the first sample before the plan starts (not measured) and at the last one
        after it ends (measured: a plan that ends in contact keeps pressing).
    timestep : float
        s. Simulation step (the plan's 1 kHz rate).
    max_compression : float
        m. The skin under the patch bottoms out (becomes rigid) beyond this indentation.
    contact_distance : float
        m. Contact mode where the planned contact point is this close above the depth's skin.
    contact_stiffness, contact_damping : float
        N/m, N s/m. Contact mode: stiffness and damping along the finger axis.
    contact_force_saturation : float
        N. Contact mode: the controller's force along the finger axis is clipped to this.
    contact_feedforward : float
        Contact mode: share of the planned motion's inverse dynamics fed forward (1: the robot's
        dynamics model is exact; less: a model error the controller must absorb).
    soften_update : float
        s. Simulation: the rank-one tendons follow the plan's configuration in steps this long
        (the robot recomputes them every 1 ms cycle).
    """

    force_limit: float = _SAFETY.rehearsal_force_limit
    contact_threshold: float = 0.05
    tracking_joint: float = 0.03
    tracking_patch: float = 0.010
    torque_fraction: float = 0.9
    stiffness: str = "ecoflex-0030"
    friction: float = 0.5
    damping_time: float = 0.01
    kp: tuple = (600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 50.0)
    kd: tuple = (50.0, 50.0, 50.0, 20.0, 20.0, 20.0, 10.0)
    armature: float = 0.1
    settle: float = 0.3
    timestep: float = 0.001
    max_compression: float = 0.03
    contact_distance: float = _SAFETY.contact_mode_distance
    contact_stiffness: float = _SAFETY.contact_normal_stiffness
    contact_damping: float = _SAFETY.contact_normal_damping
    contact_force_saturation: float = _SAFETY.contact_force_saturation
    contact_feedforward: float = _SAFETY.contact_feedforward
    soften_update: float = 0.02

    @classmethod
    def from_safety(cls, config: "SafetyConfig | dict | None", **changes) -> "RehearsalConfig":
        """The defaults with the :data:`FROM_SAFETY` fields of a safety config (or a plan file's
        recorded config dict; fields it lacks keep their defaults), then ``changes``. The force
        limit is the smaller of the recorded one and the installed ``safety/defaults.json``'s."""
        if config is None:
            d = {}
        elif isinstance(config, SafetyConfig):
            d = config.to_dict()
        elif isinstance(config, dict):
            d = config
        else:
            raise InputError(f"safety config: expected a SafetyConfig or a dict, got {type(config).__name__}")
        picked = {}
        for ours, theirs in FROM_SAFETY.items():
            if theirs in d:
                v = d[theirs]
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v < 0:
                    raise InputError(f"safety config: {theirs} must be a non-negative number, got {v!r}")
                picked[ours] = float(v)
        # a recorded force limit never loosens the installed one (the controller's numbers are
        # what the plan says the robot runs: they are rehearsed as recorded)
        picked["force_limit"] = min(picked.get("force_limit", np.inf), float(SafetyConfig.load().rehearsal_force_limit))
        return replace(cls(), **picked, **changes)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["kp"], d["kd"] = list(self.kp), list(self.kd)
        d["torque_limits"] = TORQUE_LIMITS.tolist()
        return d
