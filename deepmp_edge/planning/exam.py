"""The whole examination as one plan: reach the nipple, then the seven wedge paths.

Sequence: RTP (robot state -> contact at the nipple), then for each wedge path k = 1..7 the wedge
itself (from the nipple along the skin towards the phantom's edge) and, before every wedge but
the first, a transfer back to the nipple (lift off where the finger is, travel hovering
``PlanningConfig.hover`` above the skin, come down on the nipple). One rule for the start: every
segment starts exactly where the previous one ended, and every wedge starts where the robot is
(the nipple, on the posture the reach ended in). Every segment passes the full safety stage and
its task checks on its own; transfers are geometric (no model: hovering, or high above the
skin when the hovering one is refused) and are checked under the 'transfer' contact rules (the tactile finger may touch only at both ends). The exam checks that
every wedge is in and that their directions are distinct, and reports the share of the skin
within 10 mm of a palpated path.

A wedge that cannot be planned is reported with its reason; :func:`plan_exam` then refuses the
exam unless ``allow_partial``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from deepmp_edge import safety
from deepmp_edge.core.errors import Refusal
from deepmp_edge.core.robot import IKError, forward_kinematics
from deepmp_edge.core.tasks import N_WEDGES, WPP_END_HEIGHT
from deepmp_edge.planning.exam_workers import ExamWorkers, serial_map
from deepmp_edge.planning.planner import ContactMarginRefusal, Perception, Plan, Planner, plan_prediction, wedge_goal
from deepmp_edge.planning.transfer import EXACT_STATE, plan_transfer, transfer_trajectory
from deepmp_edge.planning.values import ConditioningRefusal, Prediction
from deepmp_edge.planning.via_points import wedge_start_states
from deepmp_edge.safety.task import TaskRefusal, coverage, exam_checks

__all__ = ["EXACT_STATE", "Exam", "transfer_trajectory", "plan_transfer", "plan_exam"]

@dataclass
class Exam:
    """A planned examination.

    Attributes
    ----------
    segments : list of Plan, in execution order (RTP, wedge 1, transfer, wedge 2, ...)
    skipped : list of dict (path, reason): wedge paths left out
    checks : list of safety.Check, the exam's own checks (every wedge in, distinct directions)
    coverage : float, share of the phantom's skin within 10 mm of a palpated wedge
    """

    segments: list
    skipped: list = field(default_factory=list)
    checks: list = field(default_factory=list)
    coverage: float = 0.0
    expected_wedges: int = N_WEDGES
    allow_partial: bool = False

    @property
    def wedges(self) -> list:
        return [s for s in self.segments if s.task == "wpp"]

    def summary(self) -> dict:
        return {"wedges": len(self.wedges), "expected_wedges": self.expected_wedges,
                "allow_partial": self.allow_partial, "coverage": self.coverage,
                "checks": [c.to_dict() for c in self.checks]}


def _wedge_from(planner: Planner, perception: Perception, pred: Prediction, goal_skin: np.ndarray,
                target_q: np.ndarray, q_now: np.ndarray, nipple_q: np.ndarray | None = None,
                backward: np.ndarray | None = None, back: Plan | None = None,
                contact_margin: bool = True) -> list[Plan]:
    """The wedge of prediction ``pred`` from ``target_q``, after the transfer that brings the
    robot there from ``q_now`` (none if it is there already).

    The wedge is planned first, from ``target_q``: a refused wedge costs no transfer (on the demo
    scene's exam, four refused attempts each re-planned the same 0.12 s transfer back to the
    nipple). The transfer is then ``back`` when given (planned already from ``q_now`` to
    ``target_q``), else planned; it ends on ``target_q`` within ``EXACT_STATE``, and the wedge is
    planned again from its end should it not.

    When the transfer is refused and ``nipple_q`` (the posture the reach ended in) is another
    posture, the robot goes there first and re-postures on the spot (lift off the nipple, turn,
    come down on it again): a re-posture of up to half a wrist turn while travelling from a
    wedge's end can sweep the finger through the skin where the same turn above the nipple does
    not (1 of 20 development exams with the phantom anywhere in the reach regions lost a wedge
    that way). ``backward``: the wedge's knots solved backwards to ``target_q``
    (:func:`~deepmp_edge.planning.via_points.condition_wpp`); ``contact_margin``:
    :func:`plan_prediction`'s."""
    sc, pc = planner.safety_config, planner.config
    if np.max(np.abs(q_now - target_q)) <= 1e-9:
        return [plan_prediction(pred, perception, q_now, sc, pc, goal_skin, backward=backward,
                                contact_margin=contact_margin)]
    wedge = plan_prediction(pred, perception, target_q, sc, pc, goal_skin, backward=backward,
                            contact_margin=contact_margin)
    if back is not None:
        transfers = [back]
    else:
        scene = perception.scene
        try:
            transfers = [plan_transfer(q_now, target_q, scene, sc, pc)]
        except (IKError, safety.PlanRefused):
            if nipple_q is None or np.max(np.abs(q_now - nipple_q)) <= 1e-9 or np.max(np.abs(target_q - nipple_q)) <= 1e-9:
                raise
            transfers = [plan_transfer(q_now, nipple_q, scene, sc, pc)]
            transfers.append(plan_transfer(transfers[-1].safe.q[-1], target_q, scene, sc, pc))
    end = transfers[-1].safe.q[-1]
    if np.max(np.abs(end - target_q)) > EXACT_STATE:
        wedge = plan_prediction(pred, perception, end, sc, pc, goal_skin, backward=backward,
                                contact_margin=contact_margin)
    return transfers + [wedge]


class _Known(Refusal):
    """A first attempt refused when it was planned ahead (``_wedge``'s ``known``), with its reason."""


@dataclass(frozen=True)
class _Refused:
    """Why a piece planned ahead was refused (it crosses process boundaries: plain data)."""

    reason: str
    conditioning: bool = False  # a ConditioningRefusal: the model's wedge is not this one
    margin: bool = False  # a ContactMarginRefusal: safe, short of the planner's contact margin only


def _wedge(planner: Planner, perception: Perception, path: int, nipple_q: np.ndarray,
           q_now: np.ndarray, known: _Refused | None = None, back: Plan | None = None) -> list[Plan]:
    """Wedge ``path`` and the transfer before it, searched cheapest first.

    First from the nipple posture the reach ended in (after a transfer back there when the
    robot is elsewhere), to the wedge's full end and then to ends where the skin is higher, in
    ``PlanningConfig.wedge_end_retreat_steps`` steps up to ``wedge_end_retreat`` (a few
    millimetres shorter, where the steep outer slope brings the hand too close to the table or
    presses the patch's edge into the skin: no other posture helps with those; and where the
    wedge keeps less than ``PlanningConfig.wedge_min_contact`` of its length on the measured
    skin). Should an end fail that contact margin only, the longest such end is planned once
    more held to the gate's minimum alone, before any re-posture. Only then from
    postures solved backwards from the longest of those ends (up to
    ``PlanningConfig.wedge_start_candidates`` of :func:`wedge_start_states`, each a re-posture
    of the arm on the nipple: 4-18 s of motion). At most ``wedge_end_retreat_steps`` + 1 +
    ``wedge_start_candidates`` attempts (10): a development exam whose two outer wedges failed
    at every posture planned for 109 s (load 10) when every end tried every posture (one more
    with the contact-margin fallback). The
    wedge's task goal is the end it was planned to, and the plan records it.

    The model is asked from the nipple posture the reach ended in, for every start: that is the
    posture a wedge starts from in its demonstrations, and a model given the start (a start-relative
    head, ``q = start + Phi w``) extrapolates from a posture solved backwards (a flipped wrist is
    half a turn away on joints 5 and 7) to motions 150-300 mm long; its motion and shape, from its
    own posture, are what the conditioning keeps and checks against the measured wedge, while the
    wedge itself starts exactly at the robot's state.

    ``known``: how the first attempt (from the nipple posture, to the first end) was already
    refused, so it is not planned again; ``back``: the transfer from ``q_now`` to the nipple
    posture, when already planned."""
    first: Refusal | None = None
    last: Refusal | None = None
    cfg = planner.config
    steps = max(1, int(cfg.wedge_end_retreat_steps))
    longest = None  # (goal on the skin, prediction) of the longest end the model's wedge agrees with
    margin = None  # ... and of the longest that failed only the planner's contact margin
    for n, end_height in enumerate(WPP_END_HEIGHT + cfg.wedge_end_retreat * np.arange(steps + 1) / steps):
        goal_skin, pixel = wedge_goal(perception, path, end_height)
        pred = planner.predict(perception, "wpp", pixel, nipple_q)
        try:
            if n == 0 and known is not None:
                raise (ConditioningRefusal if known.conditioning else _Known)(known.reason)
            return _wedge_from(planner, perception, pred, goal_skin, nipple_q, q_now, back=back)
        except ConditioningRefusal as exc:  # the model's wedge is not this one: no other start helps
            first, last = first or exc, exc
            continue
        except (IKError, safety.PlanRefused, _Known) as exc:
            first, last = first or exc, exc
            if margin is None and (isinstance(exc, ContactMarginRefusal)
                                   or (known is not None and known.margin and n == 0)):
                margin = (goal_skin, pred)
        longest = longest or (goal_skin, pred)
    if margin is not None:  # safe, and in contact by the gate's measure, from the nipple posture: before any re-posture
        try:
            return _wedge_from(planner, perception, margin[1], margin[0], nipple_q, q_now, back=back,
                               contact_margin=False)
        except (IKError, safety.PlanRefused) as exc:
            last = exc
    if longest is not None:  # re-postures for that end only (bounds the search)
        goal_skin, pred = longest
        for _, (alt, chain) in zip(range(cfg.wedge_start_candidates), wedge_start_states(pred, perception, goal_skin, cfg)):
            try:
                return _wedge_from(planner, perception, pred, goal_skin, alt, q_now, nipple_q, chain)
            except (IKError, safety.PlanRefused) as exc:
                last = exc
    if last is None or isinstance(last, _Known):
        last = IKError(f"wedge {path}: no posture at the nipple follows the wedge backwards from its end", 0.0, nipple_q)
    raise last from first


def _first_wedge(planner: Planner, perception: Perception, path: int, nipple_q: np.ndarray) -> Plan | _Refused:
    """Wedge ``path`` from the nipple posture to its first end (``WPP_END_HEIGHT``): the first
    attempt of :func:`_wedge` with the robot at the nipple, or why it was refused."""
    try:
        goal_skin, pixel = wedge_goal(perception, path, WPP_END_HEIGHT)
        pred = planner.predict(perception, "wpp", pixel, nipple_q)
        return plan_prediction(pred, perception, nipple_q, planner.safety_config, planner.config, goal_skin)
    except (IKError, safety.PlanRefused, ConditioningRefusal) as exc:
        return _Refused(str(exc), isinstance(exc, ConditioningRefusal), isinstance(exc, ContactMarginRefusal))
    except Refusal as exc:  # no end on the skin for this wedge (DetectionError): _wedge says so again
        return _Refused(str(exc), conditioning=True)


def _transfer_or_refused(planner: Planner, perception: Perception, q_from: np.ndarray, q_to: np.ndarray) -> Plan | _Refused:
    """:func:`plan_transfer` between two contacts, or why it was refused."""
    try:
        return plan_transfer(q_from, q_to, perception.scene, planner.safety_config, planner.config)
    except (IKError, safety.PlanRefused) as exc:
        return _Refused(str(exc))


def plan_exam(planner: Planner, image: np.ndarray, depth: np.ndarray, start_state: np.ndarray | None = None,
              paths=range(1, N_WEDGES + 1), allow_partial: bool = False, workers: ExamWorkers | None = None) -> Exam:
    """Plan RTP and every wedge path, chained on one timeline (see the module docstring).

    The pieces that do not depend on one another are planned first, on ``workers`` when given
    (:class:`~deepmp_edge.planning.exam_workers.ExamWorkers`; the same plans as without): every
    wedge's first attempt from the nipple posture, then the transfers back to the nipple from
    the ends of those that succeeded. The exam is then walked in order: a wedge whose first
    attempt holds from where the robot is (the nipple, or the end of the transfer that brings it
    back there exactly, within ``EXACT_STATE`` rad) is taken; any other goes through the full
    search of :func:`_wedge` from the robot's state. Only the planning order changes: every
    piece is the one :func:`_wedge` would plan.

    Raises
    ------
    OutOfDistribution, ConditioningRefusal, IKError, safety.PlanRefused
        When the reach (RTP) itself is refused.
    safety.task.TaskRefusal
        When a wedge is missing (unless ``allow_partial``; then only when none is in), or two
        wedges point the same way. Its report lists every segment's reason.
    """
    perception = planner.perceive(planner.frame(image, depth, "rtp"), "rtp")
    rtp = planner.plan(image, depth, "rtp", start_state=start_state, perception=perception)
    nipple_q = rtp.safe.q[-1]
    paths = [int(k) for k in paths]
    run = workers.map if workers is not None else serial_map
    firsts = run(planner, _first_wedge, [(perception, k, nipple_q) for k in paths])
    ok = [isinstance(f, Plan) for f in firsts]
    back_from = [i for i in range(len(paths) - 1) if ok[i] and ok[i + 1]]
    backs = dict(zip(back_from, run(planner, _transfer_or_refused,
                                    [(perception, firsts[i].safe.q[-1], nipple_q) for i in back_from])))
    segments, skipped = [rtp], []
    q_now = nipple_q
    for i, k in enumerate(paths):
        planned, known, back = None, None, None  # the plan, how its first attempt was refused, the way back
        if np.array_equal(q_now, nipple_q):
            planned, known = ([firsts[i]], None) if ok[i] else (None, firsts[i])
        else:  # back to the nipple first: planned already when the robot is where it was assumed
            ahead = i - 1 in backs and np.array_equal(q_now, firsts[i - 1].safe.q[-1])
            back = backs[i - 1] if ahead else _transfer_or_refused(planner, perception, q_now, nipple_q)
            if not isinstance(back, Plan):
                known, back = back, None
            elif np.max(np.abs(back.safe.q[-1] - nipple_q)) <= EXACT_STATE:
                planned, known = ([back, firsts[i]], None) if ok[i] else (None, firsts[i])
        if planned is None:
            try:
                planned = _wedge(planner, perception, k, nipple_q, q_now, known, back)
            except Refusal as exc:  # the last attempt's reason, and the first's when it differs
                first = exc.__cause__
                why = str(exc) + (f" (first attempt: {first})" if first is not None and str(first) != str(exc) else "")
                skipped.append({"path": k, "reason": why})
                continue
        segments += planned
        q_now = planned[-1].safe.q[-1]
    wedges = [s for s in segments if s.task == "wpp"]
    checks = exam_checks([w.goal for w in wedges], len(paths), planner.safety_config, allow_partial)
    paths_xyz = [forward_kinematics(w.safe.q[::20])[0] for w in wedges]
    exam = Exam(segments=segments, skipped=skipped, checks=checks, coverage=coverage(paths_xyz, perception.scene),
                expected_wedges=len(paths), allow_partial=allow_partial)
    failed = [c for c in checks if not c.passed]
    if failed or not wedges:
        report = safety.SafetyReport(task="exam", config=planner.safety_config.to_dict(),
                                     start_state=rtp.safe.report.start_state)
        why = "; ".join(f"path {s['path']}: {s['reason']}" for s in skipped)
        c = failed[0] if failed else checks[0]
        raise TaskRefusal(f"exam incomplete: {c.name} = {c.value:g} against {c.limit:g}"
                          + (f" ({why[:600]})" if why else ""), report)
    return exam
