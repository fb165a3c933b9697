"""The embedded default (``deepmp-edge demo`` / ``make demo``): simulate, examine, check against truth.

One scene (a phantom drawn in region A) is rendered by the dataset simulator and written as the
robot's camera would deliver it (``exam-image.png``, ``exam-depth.npy``); the whole examination
(the reach to the nipple, then the seven wedge paths with the transfers between them) is planned
by the zoo model through conditioning, the safety stage and the task checks exactly as
``deepmp-edge plan --task exam`` does, and written as one plan file with its picture. What the
plan does is then measured against the simulator's true phantom (not the depth the planner
saw): where the finger ends after the reach, how much of each wedge stays in contact with the
true skin, and how much of the skin the wedges cover. Every number printed is measured in this
run.
"""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np

from deepmp_edge.io.inputs import read_depth, read_image
from deepmp_edge.planning.exam import plan_exam
from deepmp_edge.planning.plan_file import write_plans
from deepmp_edge.planning.planner import Planner
from deepmp_edge.planning.plot import plot_plan
from deepmp_edge.sim.demonstrations import RTP_REGIONS
from deepmp_edge.sim.phantom import Phantom
from deepmp_edge.sim.render import render_scene
from deepmp_edge.sim.truth import true_contact_target, wedge_truth

__all__ = ["run_demo"]


def _save_inputs(out: Path, name: str, rgb: np.ndarray, depth: np.ndarray) -> tuple[Path, Path]:
    img_path, depth_path = out / f"{name}-image.png", out / f"{name}-depth.npy"
    if not cv2.imwrite(str(img_path), rgb[:, :, ::-1]):
        raise OSError(f"could not write {img_path}")
    np.save(depth_path, depth)
    return img_path, depth_path


def run_demo(out: str | Path, seed: int = 7, model: str = "cnn_residual") -> list[str]:
    """Run the demo into folder ``out``; returns the lines to print.

    Raises
    ------
    Refusal : if the planner refuses the simulated scene (reported, not hidden: the demo then
        fails with the reason)
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    planner = Planner(model=model)
    intr = planner.intrinsics("rtp")
    lines = [f"deepmp-edge demo: model {model}, seed {seed}, output in {out}/"]

    reg = RTP_REGIONS["A"]
    r, a = 0.6 * reg.radius * np.sqrt(rng.random()), rng.uniform(0, 2 * np.pi)
    phantom = Phantom(reg.centre[0] + r * np.cos(a), reg.centre[1] + r * np.sin(a), rng.uniform(-np.pi, np.pi))
    rgb, depth = render_scene(phantom, rng)
    img_path, depth_path = _save_inputs(out, "exam", rgb, depth)
    img, dep = read_image(img_path, intr), read_depth(depth_path, intr)
    t0 = time.perf_counter()
    exam = plan_exam(planner, img, dep, allow_partial=True)
    dt = time.perf_counter() - t0
    write_plans(out / "plan-exam.json", exam.segments, exam.skipped, exam=exam.summary())
    plot_plan(out / "plan-exam.png", img, exam.segments, depth=dep)
    rtp = exam.segments[0]
    goal = true_contact_target(phantom, phantom.nipple[:2], planner.config.indentation)
    duration = sum(s.duration for s in exam.segments)
    lines += [
        f"scene: phantom at ({phantom.x:.3f}, {phantom.y:.3f}) m, yaw {phantom.yaw:+.2f} rad (region A)",
        f"exam:  {len(exam.segments)} segments, {duration:.1f} s at 1 kHz, planned in {dt:.1f} s; "
        f"OOD score {rtp.ood_score:.4f} (threshold {rtp.ood_threshold:.4f})",
        f"reach: the tactile patch ends {1000 * np.linalg.norm(rtp.contact_end - goal):.1f} mm from the true "
        f"nipple pressed {1000 * planner.config.indentation:.0f} mm into the true skin "
        f"(raw model test AveED: {_card_ed(planner, 'rtp')})",
    ]
    for w in exam.wedges:
        m = wedge_truth(phantom, w.safe.q, planner.config.wedge_indentation)
        lines.append(f"wedge: {m['length_mm']:.0f} mm long towards {np.degrees(m['theta']):+.0f} deg, "
                     f"{100 * m['contact_fraction']:.0f} % of it in contact with the true skin, ending "
                     f"{m['end_mm']:.1f} mm from the ideal wedge end")
    for s in exam.skipped:
        lines.append(f"wedge path {s['path']} left out: {s['reason']}")
    lines += [
        f"exam:  {len(exam.wedges)} of 7 wedge paths, {100 * exam.coverage:.0f} % of the skin within 10 mm of a "
        f"palpated path",
        f"       -> {out / 'plan-exam.json'}, {out / 'plan-exam.png'}",
    ]
    return lines


def _card_ed(planner, task: str) -> str:
    card = planner.zoo_model(task).card
    try:
        return f"{card['metrics']['overall']['ave_ed_mm']:.1f} mm"
    except (KeyError, TypeError):
        return "n/a"
