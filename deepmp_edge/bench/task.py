"""Task success on unseen scenes: does a safe plan actually palpate? (``deepmp-edge bench task``)

Scenes are drawn fresh from a seed, rendered by the simulator and planned through the public API
exactly as ``deepmp-edge plan`` does: reach scenes put the phantom anywhere in the RTP regions
A-D at any yaw (the RTP models' domain); exam scenes take one of the WPP configurations I-IV
moved up to 15 mm and turned up to 0.15 rad (the poses the WPP models were trained on) and,
with ``reach_exams``, reach scenes (wherever a user may put the phantom: the wedge models then
see poses they were not trained on, and the conditioning must bring them onto the measured
wedge or refuse them). What
the plan does is then measured INDEPENDENTLY of the planner, against the simulator's true
phantom (its analytic surface, not the depth the planner saw):

- RTP: where the tactile patch ends against the true nipple pressed ``indentation`` into the true
  skin along its normal; whether it is in contact there and how deep it presses (along the true normal).
- WPP (every wedge of every exam): accepted or refused; its end against the ideal wedge end on
  the true skin in the wedge's own direction (the dataset's end rule); the share of its length
  in contact with the true skin (0.5-8 mm along the true normal); its deepest press into the true
  skin; its start against the robot's state (it must start exactly there).
- Exam: all seven wedges in; the share of the true skin within 10 mm of a palpated path;
  warm planning time; how long the robot takes to execute it (the segments' retimed durations)
  and its longest transfer; the deepest press of a transfer's contact point into the true skin
  (a transfer touches it only where it lifts off and lands).
- Raw networks (``conditioning=False``, the paper's setting) beside the conditioned plans.

Every share comes with its Wilson 95% interval, every quantile with a bootstrap 95% interval over
scenes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from deepmp_edge.core.camera import D435I, camera_extrinsics
from deepmp_edge.core.errors import Refusal
from deepmp_edge.core.robot import forward_kinematics
from deepmp_edge.planning.exam import plan_exam
from deepmp_edge.planning.planner import Planner
# the generator's own scene draws (per task, with its in-view check), so the benchmark's scenes
# are the training domain's by construction
from deepmp_edge.sim.demonstrations import RTP_REGIONS, WPP_CONFIGURATIONS
from deepmp_edge.bench.stats import proportion_ci
from deepmp_edge.sim.domain import DOMAINS, dataset_calibration
from deepmp_edge.sim.placement import rtp_scene, wpp_scene
from deepmp_edge.sim.phantom import Phantom, surface_height
from deepmp_edge.sim.render import render, render_scene
from deepmp_edge.sim.truth import CONTACT_RANGE, true_contact_target, true_depth, wedge_truth

__all__ = ["TaskOptions", "DOMAIN_NAMES", "draw_task_scene", "run_task", "task_markdown", "bootstrap_ci"]


@dataclass(frozen=True)
class TaskOptions:
    """Benchmark size: ``rtp`` reach scenes, ``exams`` full examinations on the WPP configurations
    I-IV (the paper's exam set-up) and ``reach_exams`` on reach scenes (the phantom anywhere in
    the RTP regions A-D at any yaw: where a user may put it), from ``seed``.

    ``domain``: 'train' draws every scene from generator 2's training domain (phantom shape and
    looks, camera jitter, lens, D435i depth artefacts, gripper, shadows, distractors: what a
    model was trained on, never these scenes), 'shift' from the held-out domain (parameters
    outside the training ranges, a systematic calibration error), 'nominal' the default
    phantom under the nominal camera (the first benchmark's scenes).
    """

    seed: int = 2026
    rtp: int = 40
    exams: int = 10
    reach_exams: int = 0
    model: str = "cnn_residual"
    threads: int = 1
    domain: str = "train"


DOMAIN_NAMES = ("train", "shift", "nominal")


def _nominal_scene(rng: np.random.Generator, exam: bool):
    """The default phantom under the nominal camera: for an exam one of the WPP configurations
    I-IV moved up to 15 mm and turned up to 0.15 rad, for a reach anywhere in regions A-D."""
    if exam:
        x, y, yaw = list(WPP_CONFIGURATIONS.values())[int(rng.integers(0, 4))]
        ph = Phantom(x + rng.uniform(-0.015, 0.015), y + rng.uniform(-0.015, 0.015), yaw + rng.uniform(-0.15, 0.15))
    else:
        reg = RTP_REGIONS["ABCD"[int(rng.integers(0, 4))]]
        r, a = reg.radius * np.sqrt(rng.random()), rng.uniform(0.0, 2 * np.pi)
        ph = Phantom(reg.centre[0] + r * np.cos(a), reg.centre[1] + r * np.sin(a), rng.uniform(-np.pi, np.pi))
    rgb, depth = render_scene(ph, rng)
    return ph, rgb, depth


def draw_task_scene(rng: np.random.Generator, domain: str, exam: bool, calibration=None):
    """One fresh scene: (true phantom, rgb (H, W, 3) uint8, depth (H, W) float32 metres).

    Reach scenes put the phantom anywhere in the RTP regions A-D at any yaw (the RTP models'
    domain), exam scenes at one of the WPP configurations I-IV with the dataset's pose jitter
    (the WPP models were trained on those four poses only). The planner is given the nominal
    (calibrated) camera; the frame is rendered from the drawn true pose.
    """
    if domain == "nominal":
        return _nominal_scene(rng, exam)
    dom = DOMAINS[domain]
    ext = camera_extrinsics()
    sd = (wpp_scene(rng, "I II III IV".split()[int(rng.integers(0, 4))], dom, ext, calibration) if exam
          else rtp_scene(rng, "ABCD"[int(rng.integers(0, 4))], dom, ext, calibration))
    out = render(sd.phantom, rng, D435I, sd.true_extrinsics, list(sd.distractors), sd.style)
    return sd.phantom, out.rgb, out.depth


def bootstrap_ci(values: np.ndarray, stat, n: int = 2000, seed: int = 0) -> tuple[float, float, float]:
    """``stat(values)`` and its percentile-bootstrap 95% interval (NaN for an empty sample)."""
    v = np.asarray(values, dtype=float)
    if len(v) == 0:
        return float("nan"), float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    boots = np.array([stat(v[rng.integers(0, len(v), len(v))]) for _ in range(n)])
    return float(stat(v)), float(np.percentile(boots, 2.5)), float(np.percentile(boots, 97.5))


def share_ci(flags) -> tuple[float, float, float]:
    """The share of true ``flags`` and its Wilson 95% interval (NaN for an empty sample): a
    bootstrap of 20 successes in 20 would claim [1, 1]."""
    f = np.asarray(flags, dtype=bool)
    if len(f) == 0:
        return float("nan"), float("nan"), float("nan")
    c = proportion_ci(int(f.sum()), len(f))
    return float(c["share"]), c["lo"], c["hi"]


def run_task(opts: TaskOptions, log=print) -> dict:
    """Run the benchmark; returns a JSON-able dict (see the module docstring)."""
    if opts.domain not in DOMAIN_NAMES:
        raise ValueError(f"domain: expected one of {', '.join(DOMAIN_NAMES)}, got {opts.domain!r}")
    planner = Planner(model=opts.model, threads=opts.threads)
    ind = planner.config.indentation
    rng = np.random.default_rng(opts.seed)
    calib = None if opts.domain == "nominal" else dataset_calibration(opts.seed, DOMAINS[opts.domain])
    rtp = {"conditioned": [], "raw": [], "refused": [], "raw_refused": [], "in_contact": [], "press_mm": []}
    for i in range(opts.rtp):
        ph, rgb, depth = draw_task_scene(rng, opts.domain, False, calib)
        goal = true_contact_target(ph, ph.nipple[:2], ind)
        for mode in ("conditioned", "raw"):
            try:
                plan = planner.plan(rgb, depth, "rtp", conditioning=mode == "conditioned")
            except Refusal as exc:
                rtp["refused" if mode == "conditioned" else "raw_refused"].append(str(exc)[:160])
                continue
            rtp[mode].append(1000 * float(np.linalg.norm(plan.contact_end - goal)))
            if mode == "conditioned":
                press = float(true_depth(ph, plan.contact_end[None])[0])
                rtp["in_contact"].append(press >= CONTACT_RANGE[0])
                rtp["press_mm"].append(1000 * press)
        log(f"rtp {i + 1}/{opts.rtp}: conditioned {len(rtp['conditioned'])} ok, raw {len(rtp['raw'])} ok")
    wedges, exams = [], []
    n_exams = opts.exams + opts.reach_exams
    for i in range(n_exams):
        kind = "wpp" if i < opts.exams else "reach"
        ph, rgb, depth = draw_task_scene(rng, opts.domain, kind == "wpp", calib)
        t0 = time.perf_counter()
        try:
            exam = plan_exam(planner, rgb, depth, allow_partial=True)
        except Refusal as exc:
            exams.append({"ok": False, "wedges": 0, "scene": kind, "reason": str(exc)[:200],
                          "seconds": time.perf_counter() - t0})
            wedges += [{"accepted": False, "reason": "exam refused"}] * 7
            continue
        dt = time.perf_counter() - t0
        for w in exam.wedges:
            m = wedge_truth(ph, w.safe.q, planner.config.wedge_indentation)
            m["accepted"] = True
            m["start_offset_rad"] = float(np.max(np.abs(w.safe.q[0] - w.safe.report.start_state)))
            wedges.append(m)
        wedges += [{"accepted": False, "reason": s["reason"][:200]} for s in exam.skipped]
        # true coverage: the true skin within 10 mm of the wedges' contact points
        pts = np.concatenate([forward_kinematics(w.safe.q[::20])[0][:, :2] for w in exam.wedges]) if exam.wedges else np.zeros((0, 2))
        gx, gy = np.meshgrid(np.arange(ph.x - 0.12, ph.x + 0.12, 0.003), np.arange(ph.y - 0.12, ph.y + 0.12, 0.003))
        xy = np.column_stack([gx.ravel(), gy.ravel()])
        skin = xy[surface_height(ph, xy[:, 0], xy[:, 1]) - ph.base_top > 0.005]
        near = np.zeros(len(skin), bool)
        for chunk in np.array_split(np.arange(len(pts)), max(1, len(pts) // 200)):
            near |= (((skin[:, None] - pts[None, chunk]) ** 2).sum(-1) <= 0.01**2).any(1)
        transfers = [s.duration for s in exam.segments if s.task == "transfer"]
        transfer_depth = [float(true_depth(ph, forward_kinematics(s.safe.q[::10])[0]).max())
                          for s in exam.segments if s.task == "transfer"]
        exams.append({"ok": len(exam.wedges) == 7, "wedges": len(exam.wedges), "scene": kind, "coverage": float(near.mean()),
                      "coverage_planner": exam.coverage, "seconds": dt,
                      "execution_s": float(sum(s.duration for s in exam.segments)),
                      "longest_transfer_s": float(max(transfers, default=0.0)),
                      "transfer_max_depth_mm": 1000 * max(transfer_depth, default=float("nan")),
                      "skipped": [{"path": s.get("path"), "reason": s["reason"][:300]} for s in exam.skipped]})
        log(f"exam {i + 1}/{n_exams} ({kind} scene): {len(exam.wedges)}/7 wedges, coverage {near.mean():.2f}, {dt:.1f} s")
    acc = [w for w in wedges if w["accepted"]]
    res = {
        "options": opts.__dict__,
        "rtp": {
            "scenes": opts.rtp,
            "accepted": share_ci(np.r_[np.ones(len(rtp["conditioned"])), np.zeros(len(rtp["refused"]))]),
            "end_mm_p50": bootstrap_ci(rtp["conditioned"], np.median),
            "end_mm_p95": bootstrap_ci(rtp["conditioned"], lambda v: np.percentile(v, 95)),
            "end_mm_max": float(np.max(rtp["conditioned"])) if rtp["conditioned"] else float("nan"),
            "in_contact": share_ci(rtp["in_contact"]),
            "press_mm_p50": bootstrap_ci(rtp["press_mm"], np.median),
            "press_mm_max": float(max(rtp["press_mm"], default=float("nan"))),
            "raw_end_mm_p50": bootstrap_ci(rtp["raw"], np.median),
            "raw_end_mm_p95": bootstrap_ci(rtp["raw"], lambda v: np.percentile(v, 95)),
            "raw_accepted": share_ci(np.r_[np.ones(len(rtp["raw"])), np.zeros(len(rtp["raw_refused"]))]),
            "refusals": rtp["refused"],
        },
        "wpp": {
            "wedges": len(wedges),
            "accepted": share_ci([w["accepted"] for w in wedges]),
            "end_mm_p95": bootstrap_ci([w["end_mm"] for w in acc], lambda v: np.percentile(v, 95)),
            "end_mm_p50": bootstrap_ci([w["end_mm"] for w in acc], np.median),
            "contact_fraction_min": float(min((w["contact_fraction"] for w in acc), default=float("nan"))),
            "contact_fraction_p05": bootstrap_ci([w["contact_fraction"] for w in acc], lambda v: np.percentile(v, 5)),
            "contact_under_090": share_ci([w["contact_fraction"] < 0.90 for w in acc]),
            "max_depth_mm_p99": bootstrap_ci([w["max_depth_mm"] for w in acc], lambda v: np.percentile(v, 99)),
            "max_depth_mm_max": float(max((w["max_depth_mm"] for w in acc), default=float("nan"))),
            "over_press": share_ci([w["max_depth_mm"] > 1000 * CONTACT_RANGE[1] for w in acc]),
            "length_mm_p50": bootstrap_ci([w["length_mm"] for w in acc], np.median),
            "start_offset_rad_max": float(max((w["start_offset_rad"] for w in acc), default=float("nan"))),
            "refusals": [w["reason"] for w in wedges if not w["accepted"]],
        },
        "exam": {
            "exams": opts.exams,
            "all_seven": share_ci([e["ok"] for e in exams]),
            "all_seven_wpp_scenes": share_ci([e["ok"] for e in exams if e["scene"] == "wpp"]),
            "all_seven_reach_scenes": share_ci([e["ok"] for e in exams if e["scene"] == "reach"]),
            "coverage_p50": bootstrap_ci([e["coverage"] for e in exams if "coverage" in e], np.median),
            "seconds_p50": bootstrap_ci([e["seconds"] for e in exams], np.median),
            "execution_s_p50": bootstrap_ci([e["execution_s"] for e in exams if "execution_s" in e], np.median),
            "execution_s_max": float(max((e["execution_s"] for e in exams if "execution_s" in e), default=float("nan"))),
            "longest_transfer_s": float(max((e["longest_transfer_s"] for e in exams if "longest_transfer_s" in e),
                                            default=float("nan"))),
            "transfer_max_depth_mm": float(np.nanmax([e.get("transfer_max_depth_mm", np.nan) for e in exams] or [np.nan])),
            "per_exam": exams,
        },
    }
    return res


def _ci(t) -> str:
    v, lo, hi = t
    return "n/a" if not np.isfinite(v) else f"{v:.3g} [{lo:.3g}, {hi:.3g}]"


def task_markdown(res: dict, machine: str = "") -> str:
    """The results as a Markdown page."""
    r, w, e = res["rtp"], res["wpp"], res["exam"]
    o = res["options"]
    lines = [
        "# Task success on unseen scenes (`deepmp-edge bench task`)",
        "",
        f"Model `{o['model']}`, seed {o['seed']} (scenes never used in development), domain `{o.get('domain', 'nominal')}`, "
        f"{o['rtp']} reach scenes and "
        f"{o['exams']} exams on the WPP configurations I-IV and {o.get('reach_exams', 0)} on reach scenes (phantom anywhere "
        "in A-D); measured against the simulator's true phantom, not the planner's depth. Values are "
        "`estimate [95% CI]`: Wilson intervals for shares, bootstrap over scenes for quantiles." + (f" Machine: {machine}." if machine else ""),
        "",
        "| measure | conditioned (the planner) | raw network (paper setting) | target |",
        "|---|---|---|---|",
        f"| RTP accepted | {_ci(r['accepted'])} | {_ci(r['raw_accepted'])} | >= 0.98 |",
        f"| RTP end to true nipple contact p50, mm | {_ci(r['end_mm_p50'])} | {_ci(r['raw_end_mm_p50'])} | <= 4 |",
        f"| RTP end to true nipple contact p95, mm | {_ci(r['end_mm_p95'])} | {_ci(r['raw_end_mm_p95'])} | <= 8 |",
        f"| RTP in contact with the true skin | {_ci(r['in_contact'])} | | |",
        f"| RTP press into the true skin at the end p50 (max {r.get('press_mm_max', float('nan')):.3g}), mm "
        f"| {_ci(r.get('press_mm_p50', (float('nan'),) * 3))} | | 0.5-8 |",
        f"| WPP wedges accepted (of {w['wedges']}) | {_ci(w['accepted'])} | | >= 0.95 |",
        f"| WPP end to ideal wedge end p50, mm | {_ci(w['end_mm_p50'])} | | |",
        f"| WPP end to ideal wedge end p95, mm | {_ci(w['end_mm_p95'])} | | <= 10 |",
        f"| WPP share of length in contact, p5 (min {w['contact_fraction_min']:.3g}) | {_ci(w['contact_fraction_p05'])} | | >= 0.90 |",
        f"| WPP wedges under 0.90 of their length in contact | {_ci(w.get('contact_under_090', (float('nan'),) * 3))} | | 0 |",
        f"| WPP deepest press into the true skin per wedge, p99 (max {w.get('max_depth_mm_max', float('nan')):.3g}), mm "
        f"| {_ci(w.get('max_depth_mm_p99', (float('nan'),) * 3))} | | <= 8 |",
        f"| WPP wedges pressing deeper than 8 mm anywhere | {_ci(w.get('over_press', (float('nan'),) * 3))} | | 0 |",
        f"| WPP length p50, mm | {_ci(w['length_mm_p50'])} | | |",
        f"| WPP start vs robot state, max rad | {w['start_offset_rad_max']:.2g} | | 0 |",
        f"| exams with all seven wedges | {_ci(e['all_seven'])} | | >= 0.90 |",
        f"| ... on the WPP configurations I-IV | {_ci(e.get('all_seven_wpp_scenes', e['all_seven']))} | | |",
        f"| ... on reach scenes (phantom anywhere in A-D) | {_ci(e.get('all_seven_reach_scenes', (float('nan'),) * 3))} | | |",
        f"| coverage (true skin within 10 mm of a wedge) p50 | {_ci(e['coverage_p50'])} | | reported |",
        f"| exam planning time p50, s (this machine, shared) | {_ci(e['seconds_p50'])} | | < 2 warm |",
        f"| exam execution time on the robot p50, s (max {e.get('execution_s_max', float('nan')):.3g}; "
        f"longest transfer {e.get('longest_transfer_s', float('nan')):.3g}) | {_ci(e.get('execution_s_p50', (float('nan'),) * 3))} | | reported |",
        f"| transfers' deepest press into the true skin (landing on the nipple), max, mm "
        f"| {e.get('transfer_max_depth_mm', float('nan')):.3g} | | <= 8 |",
        "",
    ]
    if r["refusals"]:
        lines += ["RTP refusals:", ""] + [f"- {x}" for x in r["refusals"]] + [""]
    lost = [(i, x) for i, x in enumerate(e["per_exam"]) if "skipped" in x and x["skipped"]]
    if lost:  # which exam lost which wedge, and why
        lines += ["Wedges left out (exam index in draw order, its scene, the wedge path):", ""]
        lines += [f"- exam {i} ({x['scene']} scene), path {s['path']}: {s['reason']}" for i, x in lost for s in x["skipped"]]
        lines += [f"- exam {i} ({x['scene']} scene): refused whole: {x['reason']}" for i, x in enumerate(e["per_exam"]) if "reason" in x]
        lines += [""]
    elif w["refusals"]:
        lines += ["Wedges left out:", ""] + [f"- {x}" for x in w["refusals"]] + [""]
    return "\n".join(lines)
