"""The pipeline part of ``bench latency``: the safety stage alone (with its per-stage split), the
warm :meth:`Planner.plan` end to end, the warm full examination (:func:`plan_exam`, what
``plan --task exam`` runs), and the cold ``deepmp-edge plan`` process, on one rendered home frame."""

from __future__ import annotations

import compileall
import contextlib
import time
from dataclasses import replace
from pathlib import Path
from typing import Callable

import numpy as np

import deepmp_edge
from deepmp_edge import safety
from deepmp_edge.bench.baselines import ClassicalFailure, classical_rtp
from deepmp_edge.bench.latency_options import LatencyOptions
from deepmp_edge.bench.safety_internals import safety_internals
from deepmp_edge.bench.timing import cli_command, percentiles, run_wait4, time_calls
from deepmp_edge.core import preprocess
from deepmp_edge.core.camera import D435I, camera_extrinsics
from deepmp_edge.core.promp import ProMPConfig
from deepmp_edge.core.robot import HOME
from deepmp_edge.planning.exam import plan_exam
from deepmp_edge.planning.consistency import check_frame_consistency
from deepmp_edge.planning.exam_workers import ExamWorkers
from deepmp_edge.planning.perception import check_phantom, depth_heights, detect_nipple, estimate_yaw
from deepmp_edge.planning.planner import Planner
from deepmp_edge.planning.relief import nipple_relief
from deepmp_edge.safety.scene import level_camera
from deepmp_edge.safety.skin import hole_skin
from deepmp_edge.sim.phantom import Phantom
from deepmp_edge.sim.render import render_scene

__all__ = ["demo_frame", "pipeline_latency", "perceive_parts"]

Log = Callable[[str], None]


def compile_package() -> str:
    """Write the package's bytecode (``__pycache__``) before the cold runs, as a wheel's install
    does: in a source tree run with ``PYTHONDONTWRITEBYTECODE=1`` (this project's shells) every
    module edited since its ``.pyc`` was written would otherwise be compiled again in every cold
    run. Returns what was compiled, for the table's note."""
    roots = sorted({str(Path(p)) for mod in (deepmp_edge, safety) for p in mod.__path__})
    ok = all(compileall.compile_dir(r, quiet=2) for r in roots)
    return f"bytecode written first ({len(roots)} package folders{'' if ok else ', some failed'})"


def demo_frame(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """One rendered home RGB-D frame with a phantom at the centre of region A (yaw 0.3 rad)."""
    return render_scene(Phantom(0.425, -0.03, 0.3), np.random.default_rng(seed))


def warm_exam(rgb: np.ndarray, depth: np.ndarray, model: str, zoo_dir: Path, opts: LatencyOptions, log: Log) -> dict:
    """The whole examination (reach + seven wedge paths + transfers) planned by a warm planner:
    wall and process-CPU seconds per call after one warm-up call, in this process for each
    thread count, and with the wedges on two worker processes (:class:`ExamWorkers`; CPU there
    is this process's only). A quick run times the first thread count in this process only. A
    refusal is recorded with its reason, not timed."""
    out: dict = {}
    variants = [(f"in process, {th} thread(s)", th, 0) for th in opts.threads]
    variants = variants[:1] if opts.quick else variants + [("2 worker processes", 1, 2)]
    for name, th, n_workers in variants:
        log(f"warm exam, {name}")
        p = Planner(model=model, zoo_dir=zoo_dir, threads=th)
        with ExamWorkers(p, n_workers) if n_workers else contextlib.nullcontext() as workers:
            try:
                exam = plan_exam(p, rgb, depth, workers=workers)
            except Exception as exc:  # refused (or crashed): recorded, not hidden
                out[name] = {"error": f"{type(exc).__name__}: {str(exc)[:160]}"}
                continue
            wall, cpu = [], []
            for _ in range(opts.exam_runs):
                t0, c0 = time.perf_counter(), time.process_time()
                plan_exam(p, rgb, depth, workers=workers)
                wall.append(time.perf_counter() - t0)
                cpu.append(time.process_time() - c0)
        out[name] = {"wall": percentiles(wall), "cpu": percentiles(cpu), "wedges": len(exam.wedges),
                     "segments": len(exam.segments), "skipped": exam.skipped, "workers": n_workers}
    return out


def perceive_parts(planner: Planner, rgb: np.ndarray, depth: np.ndarray, runs: int) -> dict:
    """Each step of a warm RTP plan outside the safety stage, timed on its own on the frame (in
    ``Planner.perceive``'s order, on the camera it levelled), then the model's input and its run,
    and the main thread's CPU time of the whole perception (what the critical path is on a
    machine with a free core: the consistency check's wide blur runs on a thread of its own)."""
    cfg = planner.config
    frame = planner.frame(rgb, depth, "rtp")
    per = planner.perceive(frame, "rtp")
    f = per.frame
    a = (f.depth, f.intrinsics, f.extrinsics)
    heights = depth_heights(*a)
    zm = planner.zoo_model("rtp")
    feeds = {"image": preprocess.image_tensor(f.image)}  # as Planner.predict feeds an RTP model
    if "points" in zm.input_names:
        feeds["points"] = preprocess.point_cloud(f.depth, f.intrinsics, f.extrinsics)[None]
    if "start" in zm.input_names:
        feeds["start"] = HOME[None].astype(np.float32)
    steps = {
        "frame validation (Planner.frame)": lambda: planner.frame(rgb, depth, "rtp"),
        "level_camera": lambda: level_camera(frame.depth, frame.intrinsics, frame.extrinsics),
        "depth heights": lambda: depth_heights(*a),
        "phantom check": lambda: check_phantom(*a, config=cfg, heights=heights),
        "image/depth consistency": lambda: check_frame_consistency(f.image, *a, config=cfg.consistency, heights=heights),
        "scene, levelled camera": lambda: safety.scene_from_depth(*a, replace(cfg.scene, level=False)),
        "nipple": lambda: detect_nipple(f.image, *a, heights=heights),
        "yaw": lambda: estimate_yaw(*a, heights=heights),
        "nipple relief": lambda: nipple_relief(*a, per.nipple.pixel, per.nipple.position[:2]),
        "hole skin": lambda: hole_skin(*a, per.scene),
        "frame OOD gate": lambda: planner.frame_gate().parts(f.image, f.depth),
        "model input (image tensor)": lambda: preprocess.image_tensor(f.image),
        "model run (onnxruntime)": lambda: zm.run(**feeds),
    }
    out = {k: percentiles(time_calls(fn, runs, 1)) for k, fn in steps.items()}
    cpu = []
    for _ in range(runs):
        c0 = time.thread_time()
        planner.perceive(frame, "rtp")
        cpu.append(time.thread_time() - c0)
    out["Planner.perceive, main-thread CPU"] = percentiles(cpu)
    return out


def pipeline_latency(zoo_dir: Path, model: str, manifest: dict, opts: LatencyOptions, tmp: Path, log: Log, notes: list) -> dict:
    """Safety stage alone, warm Planner.plan, cold ``deepmp-edge plan``."""
    import cv2

    rgb, depth = demo_frame()
    out: dict = {"plan_model": model, "frame": "rendered home frame, phantom at the centre of region A (deepmp_edge.sim.render_scene, seed 0)"}
    # safety stage alone, on the model's output for this frame
    log("safety stage")
    planner = Planner(model=model, zoo_dir=zoo_dir, threads=1)
    t0 = time.perf_counter()
    scene = safety.scene_from_depth(depth, D435I, camera_extrinsics())
    out["scene_from_depth_ms"] = (time.perf_counter() - t0) * 1e3
    ext = camera_extrinsics()
    out["scene_from_depth"] = percentiles(time_calls(lambda: safety.scene_from_depth(depth, D435I, ext), opts.plan_runs, 1))
    # its two parts as Planner.perceive runs them: the camera levelled once, then the scene from the levelled camera
    cam = level_camera(depth, D435I, ext)
    out["scene_from_depth_parts"] = {
        "level_camera": percentiles(time_calls(lambda: level_camera(depth, D435I, ext), opts.plan_runs, 1)),
        "scene, levelled camera": percentiles(time_calls(
            lambda: safety.scene_from_depth(depth, D435I, cam.extrinsics, safety.SceneConfig(level=False)), opts.plan_runs, 1)),
    }
    try:  # the whole perception of a warm plan (levelling, phantom, consistency, scene, nipple, yaw, the frame gate)
        frame = planner.frame(rgb, depth, "rtp")
        out["perceive"] = percentiles(time_calls(lambda: planner.perceive(frame, "rtp"), opts.plan_runs, 1))
        out["perceive_parts"] = perceive_parts(planner, rgb, depth, opts.plan_runs)
    except Exception as exc:  # refused (or crashed): recorded, not hidden
        out["perceive"] = {"error": f"{type(exc).__name__}: {str(exc)[:160]}"}
    cfg_safety = safety.SafetyConfig.load()
    inputs = []
    try:
        plan = planner.plan(rgb, depth, "rtp")
        inputs.append(("the model's plan for the frame", plan.weights, plan.weight_cov, plan.promp))
    except Exception as exc:  # refused or crashed: time the stage on the classical baseline instead
        notes.append(f"safety stage alone: the {model} plan of the rendered frame failed ({type(exc).__name__}: {str(exc)[:160]}); "
                     "timed on the classical baseline's trajectory instead")
        pcfg = ProMPConfig.from_dict(manifest[f"{model}-rtp"]["promp"])
        try:
            traj, _ = classical_rtp(rgb, depth, D435I, camera_extrinsics(), pcfg)
            inputs.append(("the classical baseline's trajectory (ridge-fitted)", traj, None, pcfg))
        except ClassicalFailure as exc2:
            notes.append(f"safety stage alone: classical baseline failed too ({exc2})")
    out["safety"] = {"error": "no input the safety stage accepts"}
    for what, x, cov, pcfg in inputs:
        stages: dict[str, list] = {}

        def once() -> None:
            p = safety.make_safe(x, HOME, scene, "rtp", cfg_safety, promp_config=pcfg, weight_cov=cov)
            for k, v in p.report.durations.items():
                stages.setdefault(k, []).append(v / 1e3)

        try:
            once()
        except Exception as exc:
            out["safety"] = {"error": f"{what} is refused: {type(exc).__name__}: {str(exc)[:160]}"}
            continue
        n_plan = len(safety.make_safe(x, HOME, scene, "rtp", cfg_safety, promp_config=pcfg, weight_cov=cov).t)
        stages.clear()
        t = time_calls(once, opts.plan_runs * 2, 1)
        stages = {k: percentiles(v[-len(t):]) for k, v in stages.items()}
        out["safety"] = {**percentiles(t), "stages": stages, "samples_1khz": int(n_plan), "input": what}
        final = safety.make_safe(x, HOME, scene, "rtp", cfg_safety, promp_config=pcfg, weight_cov=cov)
        out["safety_internals"] = safety_internals(final.weights, pcfg, scene, cfg_safety, opts)
        break
    # warm plan end to end
    out["warm_plan"] = {}
    for th in opts.threads:
        log(f"warm plan, {th} thread(s)")
        p = Planner(model=model, zoo_dir=zoo_dir, threads=th)
        for task, kw in (("rtp", {}), ("wpp", {"path": 1})):
            if f"{model}-{task}" not in manifest:
                continue
            try:
                t = time_calls(lambda: p.plan(rgb, depth, task, **kw), opts.plan_runs, 2)
                out["warm_plan"][f"{task}/{th}"] = percentiles(t)
            except Exception as exc:  # refused (OOD, unsafe) or crashed: recorded, not hidden
                t0 = time.perf_counter()
                try:
                    p.plan(rgb, depth, task, **kw)
                except Exception:
                    pass
                out["warm_plan"][f"{task}/{th}"] = {"error": f"{type(exc).__name__}: {str(exc)[:160]}",
                                                    "refused_after_ms": (time.perf_counter() - t0) * 1e3}
    out["warm_exam"] = warm_exam(rgb, depth, model, zoo_dir, opts, log)
    # cold process
    log("cold plan")
    img_path, dep_path = tmp / "frame.png", tmp / "frame.npy"
    cv2.imwrite(str(img_path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    np.save(dep_path, depth)
    cmd = [*cli_command(), "plan", str(img_path), str(dep_path), "--model", model, "--task", "rtp", "--out", str(tmp / "plan.json"), "--zoo", str(zoo_dir)]
    compiled = compile_package()
    runs = [run_wait4(cmd) for _ in range(opts.cold_runs)]
    out["cold_plan"] = {
        "command": "deepmp-edge plan frame.png frame.npy --model " + model + " --task rtp",
        "wall_s": float(np.median([r["wall_s"] for r in runs])),
        "wall_s_all": [r["wall_s"] for r in runs],
        "peak_rss_mb": float(max(r["peak_rss_mb"] for r in runs)),
        "exit_codes": [r["rc"] for r in runs],
        "bytecode": compiled,
        "stderr_tail": runs[-1]["stderr_tail"],
    }
    return out
