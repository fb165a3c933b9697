"""The embedded default (``deepmp-edge demo`` / ``make demo``): simulate, plan, compare with truth.

One RTP scene (a phantom drawn in region A) and one WPP scene (configuration I, the first wedge
path the safety stage accepts) are rendered by the dataset simulator, written as the robot's camera would deliver them
(``*-image.png``, ``*-depth.npy``), planned by the zoo model through the safety stage exactly as
``deepmp-edge plan`` does, and the planned contact point is compared with the scene's ground
truth. Every number printed is measured in this run.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["run_demo"]


def _save_inputs(out: Path, name: str, rgb: np.ndarray, depth: np.ndarray) -> tuple[Path, Path]:
    import cv2

    img_path, depth_path = out / f"{name}-image.png", out / f"{name}-depth.npy"
    if not cv2.imwrite(str(img_path), rgb[:, :, ::-1]):
        raise OSError(f"could not write {img_path}")
    np.save(depth_path, depth)
    return img_path, depth_path


def run_demo(out: str | Path, seed: int = 7, model: str = "cnn_residual") -> list[str]:
    """Run the demo into folder ``out``; returns the lines to print.

    Raises
    ------
    OutOfDistribution, safety.PlanRefused : if the planner refuses a simulated scene (reported,
        not hidden: the demo then fails).
    """
    from deepmp_edge.sim.demonstrations import RTP_REGIONS, WPP_ANGLES, wpp_end_radius, wpp_phantom
    from deepmp_edge.sim.render import render_scene
    from deepmp_edge.sim.phantom import Phantom, surface_point
    from deepmp_edge.io.inputs import read_depth, read_image
    from deepmp_edge.planning.plan_file import write_plans
    from deepmp_edge.planning.planner import Planner
    from deepmp_edge.planning.plot import plot_plan

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    planner = Planner(model=model)
    intr = planner.intrinsics("rtp")
    lines = [f"deepmp-edge demo: model {model}, seed {seed}, output in {out}/"]

    # RTP: home -> nipple, phantom somewhere in region A
    reg = RTP_REGIONS["A"]
    r, a = 0.6 * reg.radius * np.sqrt(rng.random()), rng.uniform(0, 2 * np.pi)
    phantom = Phantom(reg.centre[0] + r * np.cos(a), reg.centre[1] + r * np.sin(a), rng.uniform(-np.pi, np.pi))
    rgb, depth = render_scene(phantom, rng)
    img_path, depth_path = _save_inputs(out, "rtp", rgb, depth)
    img, dep = read_image(img_path, intr), read_depth(depth_path, intr)
    rtp = planner.plan(img, dep, task="rtp")
    write_plans(out / "plan-rtp.json", [rtp])
    plot_plan(out / "plan-rtp.png", img, [rtp])
    err = 1000 * np.linalg.norm(rtp.contact_end - phantom.nipple)
    lines += [
        f"RTP  phantom at ({phantom.x:.3f}, {phantom.y:.3f}) m, yaw {phantom.yaw:+.2f} rad (region A)",
        f"     safe plan: {rtp.duration:.2f} s, {len(rtp.safe.t)} points at 1 kHz, "
        f"OOD score {rtp.ood_score:.4f} (threshold {rtp.ood_threshold:.4f})",
        f"     contact point {err:.1f} mm from the true nipple "
        f"(model test AveED: {_card_ed(planner, 'rtp')})",
        f"     -> {out / 'plan-rtp.json'}, {out / 'plan-rtp.png'}",
    ]

    # WPP: configuration I; the first wedge path (1..7, targets from the detected nipple) that
    # the safety stage accepts; the refused ones are reported with their reasons
    from deepmp_edge import safety

    from deepmp_edge.planning.planner import SurfaceRefusal
    from deepmp_edge.core.robot import IKError

    ph = wpp_phantom("I")
    rgb, depth = render_scene(ph, rng)
    img_path, depth_path = _save_inputs(out, "wpp", rgb, depth)
    img, dep = read_image(img_path, intr), read_depth(depth_path, intr)
    refused: list[str] = []
    wpp = None
    for path in range(1, len(WPP_ANGLES) + 1):
        try:
            wpp = planner.plan(img, dep, task="wpp", path=path)
            break
        except (safety.PlanRefused, SurfaceRefusal, IKError) as exc:
            refused.append(f"     path {path} refused: {exc}")
    lines.append("WPP  configuration I, wedge paths from the detected nipple")
    lines += refused
    if wpp is None:
        lines.append("     no wedge path was accepted by the safety stage (nothing written)")
        return lines
    write_plans(out / "plan-wpp.json", [wpp])
    plot_plan(out / "plan-wpp.png", img, [wpp])
    theta = ph.yaw + float(WPP_ANGLES[path - 1])
    rho = wpp_end_radius(ph, theta)
    truth = surface_point(ph, ph.x + rho * np.cos(theta), ph.y + rho * np.sin(theta))
    err = 1000 * np.linalg.norm(wpp.contact_end - truth)
    lines += [
        f"     path {path}: safe plan {wpp.duration:.2f} s, {len(wpp.safe.t)} points, "
        f"OOD score {wpp.ood_score:.4f} (threshold {wpp.ood_threshold:.4f}), "
        f"model {1000 * wpp.surface_correction:.0f} mm off the skin before surface following",
        f"     end point {err:.1f} mm from the ideal terminal point "
        f"(model test AveED: {_card_ed(planner, 'wpp')})",
        f"     -> {out / 'plan-wpp.json'}, {out / 'plan-wpp.png'}",
    ]
    return lines


def _card_ed(planner, task: str) -> str:
    card = planner.zoo_model(task).card
    try:
        return f"{card['metrics']['overall']['ave_ed_mm']:.1f} mm"
    except (KeyError, TypeError):
        return "n/a"
