"""The planner's numbers, in one frozen config recorded in every plan.

Everything here can change a plan or refuse one before the safety stage sees it; the safety
stage's own limits (and the task checks a plan must pass) live in
:class:`deepmp_edge.safety.SafetyConfig`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from deepmp_edge.safety.scene import SceneConfig

__all__ = ["PlanningConfig", "ConsistencyConfig"]


@dataclass(frozen=True)
class ConsistencyConfig:
    """Thresholds of the image/depth consistency checks (:mod:`deepmp_edge.planning.consistency`,
    whose docstring gives the measurements behind each). Shapes: pixels of the 640 x 480 frame.

    Attributes
    ----------
    min_grey_std, laplacian_level, min_texture_fraction : float
        An image is texture-free (refused) when its grey-level spread is below ``min_grey_std`` or
        fewer than ``min_texture_fraction`` of its pixels have |Laplacian| > ``laplacian_level``.
    blob_sigmas : tuple of float
        Difference-of-Gaussians scales of the areola blob, pixels (areola about 40 px across).
    min_blob_contrast : float
        A blob darker than this (grey levels of the DoG response) is a confidently visible nipple.
    max_nipple_offset : float
        m. Largest image-nipple to depth-apex distance, at the apex's range; more is refused.
    apex_band : float
        m. Pixels within this of the dome's highest point form its apex.
    min_body_contrast : float
        Smallest colour contrast (pooled-std units, Lab) between the dome and the table ring
        (checked when no blob is confidently visible); less is refused.
    min_red_blue : float
        Mean red / blue over the dome below this: refused as swapped channels.
    border, search_margin : int
        Pixels along the border ignored by the blob search; the search stays within
        ``search_margin`` pixels of the depth's dome.
    rim_band : int
        Pixels either side of the dome's outline left out of the blob search: the shaded rim
        is dark too, and the search took it for the areola (module docstring of consistency).
    faint_offset : float
        m. A blob fainter than ``min_blob_contrast`` this close to the apex (a faint areola where
        the depth has its top) confirms the pair without the body test (issue 10).
    shading_contrast, min_areola_chroma : float
        A blob off the apex weaker than ``shading_contrast`` whose chromaticity differs from its
        surroundings by less than ``min_areola_chroma`` (100 x the rg-chromaticity distance, disc
        of 6 px vs ring of 12-24 px) is shading or skin mottling, not an areola: it does not refuse
        the pair, which goes to the faint and body tests (issue 10).
    """

    min_grey_std: float = 2.0
    laplacian_level: float = 4.0
    min_texture_fraction: float = 0.05
    blob_sigmas: tuple = (5.0, 15.0)
    min_blob_contrast: float = 20.0
    max_nipple_offset: float = 0.012
    apex_band: float = 0.004
    min_body_contrast: float = 0.15
    min_red_blue: float = 1.0
    border: int = 30
    search_margin: int = 30
    rim_band: int = 10
    faint_offset: float = 0.006
    shading_contrast: float = 26.0
    min_areola_chroma: float = 1.2


@dataclass(frozen=True)
class PlanningConfig:
    """Planner settings (SI units: metres, radians).

    Attributes
    ----------
    indentation : float
        Planned depth of the tactile patch into the skin along its normal (the demonstrations
        press 2-4 mm).
    wedge_indentation : float
        Planned depth along a wedge, after its start (the robot's state at the nipple contact).
        The true press differs from it by what the depth gets wrong: the silicone reads 0-2 mm
        too far (deeper), and the camera's unobservable turn about the vertical and sideways
        shift (0.2 deg, 1 mm sd) move the measured dome sideways, which on its slopes reads the
        skin up to 4-5 mm too high or too low. Against the task's contact band (0.5-8 mm along
        the true normal), on 8 development exams (56 wedges, the skin near the nipple from
        :mod:`relief`): 3 mm left two wedges 36-46 % off the true skin where the depth read it
        high, and the deepest true press was 7.1 mm; 3.5 mm: 12-18 % off on those two, deepest
        7.7 mm. Those high readings were the scene's hole fills; with the wedges on the contact
        skin (:mod:`deepmp_edge.safety.skin`) 3 mm is back: where the depth is whole the scene
        reads the skin 1.3 mm too low at the median (p5 -3.0 mm, tails to -4.5 mm), which at
        3.5 mm put the true press at 4.8 mm on average and past 8 mm on one fresh bench wedge
        (16 % of its length); at 3 mm that wedge and the development wedges that had fallen
        under full contact at 3.5 mm (seven dev exams) kept 96-100 % of their length in contact,
        and on 28 paired dev exams the deepest true press fell by 0.5 mm (7.5 -> 7.0 mm) with
        every wedge's share in contact kept at or above 0.926.
    min_scene_indentation, max_extra_indentation : float
        The nipple contact is pressed ``indentation`` below the detected nipple (its height from
        the raw depth points); where the scene's skin (a 6-pixel grid, about 5 mm at the phantom,
        which can cut the bump's top by up to 2.6 mm: measured on 12 training-domain frames, the
        scene read 0.4-3.1 mm of the planned 3 mm while the true press was 3.1-5.1 mm) reads that
        contact less than ``min_scene_indentation`` deep (the task check's minimum is 0.5 mm), it
        is pressed further along the normal, by at most ``max_extra_indentation``.
    wedge_min_contact : float
        A wedge is planned again to a shorter end (``wedge_end_retreat``) unless this share of
        its length is in contact with the measured skin (:mod:`deepmp_edge.safety.skin`), above
        the plan-file gate's ``task_contact_fraction`` (0.9): the true skin differs from the
        measured one by the camera's unobservable calibration error, and the issue's target is
        0.9 of every wedge on the true skin.
    normal_span : float
        Half-width of the skin patch whose fitted plane gives the normal (smooths the depth's
        noise and the nipple's bump).
    max_finger_tilt : float
        rad. A wedge's finger leans at most this far from vertical (the skin normal beyond it).
    tool_margin, max_tool_roll, max_roll_patch_depth : float
        m, rad, m. Where the hand or the gripper's other finger would pass closer than
        ``tool_margin`` above the measured skin along a wedge (vertically: on a development
        wedge 2.8 mm where the safety stage measured 3.6 mm to the skin mesh, 5.9 where it
        measured 3.9; its tool clearance is 4 mm), the hand rolls about the finger's axis by up
        to ``max_tool_roll``, growing along the wedge (:func:`patch.tool_roll`), provided the
        tactile patch's deepest corner is then no deeper along the skin's normal than without
        the roll, or than ``max_roll_patch_depth`` (the safety stage's limit is 8 mm; a roll
        turns the patch's diagonal uphill).
    max_patch_depth : float
        A wedge's contacts are eased back along the finger's axis where any point of the tactile
        patch's face (20 x 24 mm, flat) would be deeper than this in the measured skin mesh
        (:func:`patch.patch_lift`): beside the nipple the patch's edge covers its bump, and on
        the steep outer slope its uphill edge digs in. 1 mm below the safety stage's
        ``indentation_limit`` (8 mm): the face's lattice reads within half a millimetre of stage
        6's box test, and the ProMP between via-points adds about 0.1-0.5 mm (6 mm, with only
        the mesh's vertices in the footprint measured, lost wedges on the slope to stage 6).
    max_hole_indentation : float
        Where a wedge's skin is the plane through the valid depth pixels below the scene's
        (:mod:`deepmp_edge.safety.skin`: the scene fills the depth's holes towards the camera,
        on the dome's steep outer flank 2-4 mm too high), its contacts follow that plane, but no
        deeper than this in the scene, which the safety stage's rules read: 1 mm under
        ``max_patch_depth``, since at that depth the ProMP between via-points pushed the tactile
        patch past the 8 mm limit in stage 6 on a development exam.
    wedge_basis : int
        Basis functions per joint of a conditioned wedge's ProMP (the model's 10 cannot follow
        the wrist along the measured skin; see :func:`conditioning.refine`).
    wedge_knots : int
        Contact points along a wedge solved by inverse kinematics (via-points of the ProMP).
    rest_gain : float
        Null-space pull of the IK towards its seed (the model's joints): keeps the model's
        elbow and wrist branch.
    prior_floor_std, prior_length : float
        Regularisation of the card's covariance (:func:`conditioning.prior_covariance`):
        rad, and phase units.
    via_std : float
        rad. How tightly the conditioned ProMP holds a via-point.
    max_lateral : float
        A wedge keeps the model's sideways deviation from the straight nipple-to-target line
        up to this much; more is clipped (and recorded).
    rtp_max_goal_disagreement : float
        Refuse an RTP when the model's final contact is further than this from the measured
        nipple contact (the model predicts another phantom). The committed RTP model ends 17-22
        mm (p50) and up to 91 mm from the nipple on held-out scenes; the regions A-D where a
        phantom stands are 15-20 cm apart, so 10 cm keeps the model's own error and refuses a
        prediction of a phantom elsewhere.
    wpp_max_motion_disagreement : float
        Refuse a wedge when the model's contact displacement (its end minus its own start, plan
        view) differs from the measured wedge (target minus nipple) by more than this: the
        model's motion is what a conditioned wedge keeps, while its absolute start is replaced
        by the robot's state (the committed WPP models' first sample is 9-17 cm from the nipple
        on held-out scenes of their own configurations: they barely see where the phantom is).
        The bound is loose, about twice a wedge's length: the committed WPP models' motion is
        often 50-110 mm off (their target input is weak, issue 11), and a conditioned wedge takes
        its geometry from the measurement (it keeps at most ``max_lateral`` of the model's bow), so
        the bound refuses only a model whose motion has nothing to do with the wedge.
    max_goal_joint_change : float
        Refuse when the goal's IK moves a joint further than this from the model's q(T).
    wpp_max_start_offset : float
        A wedge path starts where the robot is; refuse when that contact point is further than
        this from the measured nipple contact.
    wedge_end_retreat : float
        An exam retries a refused wedge ending where the skin is up to this much higher (closer
        to the nipple) before it leaves the wedge out ...
    wedge_end_retreat_steps : int
        ... in this many equal steps (each costs a planning attempt; a smaller step keeps the
        wedge nearer its full length: 3 mm higher on the 50 degree outer slope is ~3.5 mm shorter).
        9 mm in 3 steps: on 3 development exams with the phantom anywhere in the reach regions,
        the 6 wedges refused from the nipple posture at full length for the gripper's finger
        within 4 mm of the skin or the tactile patch's edge in it passed 3 mm higher (3), 6 mm
        (1) or 9 mm (2); of 5 refused for joint limits or an IK branch jump, one passed at 6 mm
        and none of the others at any height up to 12 mm (those need another posture).
    wedge_start_candidates : int
        How many postures solved backwards from a wedge's end an exam tries as its start when
        the wedge cannot be followed from the nipple posture the reach ended in. Only a wedge
        whose first attempt fails pays for them. On 42 development scenes with the phantom
        anywhere in the reach regions, 3 exams lost one wedge with 2 candidates (the arm
        folded to joint 4's and 6's limits near the base, or a wrist at its limit); with 6 all
        three were complete.
    hover : float
        Height of a transfer above the skin at its middle.
    repose_height : float
        How high above its contacts a transfer that changes the arm's configuration travels when
        the hovering one is refused (:func:`transfer.high_transfer_trajectory`).
    transfer_knots : int
        Cartesian knots solved by IK along a transfer.
    transfer_basis : tuple of int
        Basis functions per joint of a transfer planned again after the first is refused, tried
        in turn (:func:`transfer.plan_transfer`).
    transfer_press_margin : float
        A transfer's contact point may press at most this much (m) deeper into the measured skin
        than at the deeper of the two contacts it joins (:func:`transfer.press_excess`); a deeper
        one is planned another way (:func:`transfer.plan_transfer`). On a fresh bench exam a
        transfer's 20-function ProMP rounded the bottom of its descent onto the nipple 3.0 mm
        below its landing (5.3 mm into the measured skin where it landed 2.3 mm deep; 8.8 mm into
        the true skin, past the safety stage's 8 mm, which holds on the measured skin only); on
        120 transfers of 20 development exams the excess was 0 at the median, 0.74 mm at the p99,
        one transfer over 1 mm.
    slow_transfer : float
        Seconds. A hovering transfer that lasts longer than this is planned high as well
        (:func:`transfer.high_transfer_trajectory`) and the shorter of the two is kept. A
        hovering re-posture swings the arm with the finger within the safety stage's approach
        distance of the skin, so it moves at the contact-speed cap: on the demo frame one took
        21.9 s where the high one took 8.6 s; a transfer that does not change the arm's
        configuration lasts 4-7 s either way (the high one 0.3 s longer), and planning the high
        one costs about 0.1 s.
    phantom_min_height, phantom_max_height : float
        Refuse a frame whose largest object on the table is not this high (what a breast
        phantom looks like from the home pose; :func:`perception.check_phantom`).
    phantom_min_diameter, phantom_max_diameter : float
        ... nor this wide (the equivalent circle of its footprint).
    phantom_max_profile_ratio : float
        ... nor rounded: area above half its height over area above a tenth of it, about 0.4
        for a dome and 1 for a box, must not exceed this.
    max_camera_tilt, max_camera_offset : float
        rad, m. The camera pose is corrected against the table it sees
        (:func:`deepmp_edge.safety.scene.level_camera`); a frame needing more is refused (the camera
        needs recalibrating: the arm's repeatability and the mount's flex are tenths of a degree
        and a millimetre).
    scene : SceneConfig
        How the collision scene is built from the depth (:func:`deepmp_edge.safety.scene_from_depth`).
    consistency : ConsistencyConfig
        When a frame's image and depth are refused as disagreeing (:mod:`consistency`).
    """

    indentation: float = 0.003
    wedge_indentation: float = 0.003
    min_scene_indentation: float = 0.001
    max_extra_indentation: float = 0.002
    wedge_min_contact: float = 0.97
    normal_span: float = 0.015
    max_finger_tilt: float = 0.7
    tool_margin: float = 0.007
    max_tool_roll: float = 0.785
    max_roll_patch_depth: float = 0.0075
    max_patch_depth: float = 0.007
    max_hole_indentation: float = 0.005
    wedge_basis: int = 20
    wedge_knots: int = 24
    rest_gain: float = 0.5
    prior_floor_std: float = 0.05
    prior_length: float = 0.25
    via_std: float = 1e-4
    max_lateral: float = 0.005
    rtp_max_goal_disagreement: float = 0.10
    wpp_max_motion_disagreement: float = 0.12
    max_goal_joint_change: float = 1.2
    wpp_max_start_offset: float = 0.006
    wedge_end_retreat: float = 0.009
    wedge_end_retreat_steps: int = 3
    wedge_start_candidates: int = 6
    hover: float = 0.015
    transfer_knots: int = 24
    repose_height: float = 0.12
    transfer_basis: tuple = (25, 40)
    transfer_press_margin: float = 0.001
    slow_transfer: float = 8.0
    phantom_min_height: float = 0.03
    phantom_max_height: float = 0.10
    phantom_min_diameter: float = 0.08
    phantom_max_diameter: float = 0.22
    phantom_max_profile_ratio: float = 0.7
    max_camera_tilt: float = 0.05
    max_camera_offset: float = 0.02
    scene: SceneConfig = SceneConfig()
    consistency: ConsistencyConfig = ConsistencyConfig()

    def to_dict(self) -> dict:
        return asdict(self)
