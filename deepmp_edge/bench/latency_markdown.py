"""``bench latency``'s results as Markdown, with the targets beside the numbers."""

from __future__ import annotations

from deepmp_edge.bench.latency_options import CNN_MODELS, TARGETS_12
from deepmp_edge.bench.tables import markdown_table

__all__ = ["latency_markdown"]


def _ms(d: dict | None, key: str = "p50_ms") -> float | None:
    return None if not d else d.get(key)


def latency_markdown(res: dict, machine: dict | None = None) -> str:
    """The results as Markdown, with the targets beside the numbers."""
    tg = res["targets"]
    lines = ["# Latency benchmark" + (" (quick)" if res["quick"] else ""), ""]
    if machine:
        lines.append(f"Machine: {machine['cpu']}, {machine['usable_cores']} usable of {machine['logical_cores']} logical cores, "
                     f"{machine.get('memory_gib')} GiB; Python {machine['python']}, onnxruntime {machine['packages'].get('onnxruntime')}, "
                     f"torch {machine['packages'].get('torch')}, numpy float32 matmul peak {machine.get('matmul_gflops')} GFLOP/s "
                     f"(all usable cores; the floor assumes that peak for {max(res['options']['threads'])} threads and its share per thread).")
        lines.append("")
    z = res["zoo"]
    lines.append(f"Batch 1, p50 / p99 over {res['options']['runs'] if not res['quick'] else min(res['options']['runs'], 20)} runs after a warm-up. "
                 f"Models measured: {', '.join(z['measured']) or 'none'}; missing from the zoo: {', '.join(z['missing']) or 'none'}.")
    lines.append("")
    ml = res.get("machine_load")
    if ml:
        per_model = "; ".join(f"{m} {r['loadavg'][0]:g}" for m, r in res["models"].items() if r.get("loadavg"))
        lines.append(f"Machine load (shared by 5 engineers; 1/5/15-min load averages on 2 cores): at the start {ml['loadavg_start']}, "
                     f"at the end {ml['loadavg_end']}" + (f"; 1-min load as each model started: {per_model}" if per_model else "")
                     + f". This process used {ml['cpu_s_this_process']} CPU s in {res.get('wall_s')} s wall. Under load, absolute wall "
                     "times are inflated; the pairs timed with alternating calls (previous session, session options, static int8) "
                     "stay comparable, and the session sweep also gives CPU time.")
        lines.append("")
    lines.append("## Models: onnxruntime vs torch eager (same weights, same process)")
    lines.append("")
    lines.append("ORT = the zoo's tuned session (`io.zoo.session_options` on the card's runtime graph where it has one, "
                 "`io/zoo_runtime.py`); previous = the model file with optimisation ALL and thread counts only (calls alternated "
                 "with ORT). Torch eager is called alternately with the tuned ORT session; its speedup is torch p50 over those "
                 "alternated ORT calls' p50 (with 2 threads torch's OpenMP pool may still spin into the next ORT call).")
    lines.append("")
    headers = ["model", "threads", "ORT graph", "ORT p50 ms", "ORT p90 ms", "ORT p99 ms", "previous p50 ms", "previous / ORT", "torch p50 ms", "torch p99 ms",
               "speedup (torch/ORT)", "target", "MFLOP", "floor ms", "ORT / floor", "same-load floor ms", "ORT / same-load floor"]
    rows = []
    for mid, r in res["models"].items():
        mflop = r["flops"]["flops"] / 1e6 if r.get("flops") else None
        for th, o in r["ort"].items():
            tr = r["torch"].get(th)
            floor = (r.get("floor_ms") or {}).get(th)
            target = f">= {tg['ort_vs_torch_speedup_cnn']:g}x" if r.get("model") in CNN_MODELS else "-"
            prev = (r.get("ort_previous_options") or {}).get(th)
            sl = (r.get("floor_same_load") or {}).get(th) or {}
            rows.append([mid, int(th), "runtime" if str(r.get("ort_graph", "")).endswith(".runtime.onnx") else "file",
                         o["p50_ms"], o.get("p90_ms"), o["p99_ms"], _ms(prev), (_ms(prev) / o["p50_ms"]) if prev else None, _ms(tr), _ms(tr, "p99_ms"),
                         tr.get("speedup_ort") if tr else None, target, mflop, floor, (o["p50_ms"] / floor) if floor else None,
                         sl.get("floor_p50_ms"), sl.get("model_over_floor_p50")])
    lines.append(markdown_table(headers, rows))
    lines.append("")
    lines.append("Floor = the graph's multiply-add FLOPs at the machine's numpy matmul peak (measured once at the start; on a "
                 "loaded machine it is low). Same-load floor = the FLOPs at the rate of a 768x768 onnxruntime SGEMM timed in calls "
                 "alternated with the model's (same threads), its ratio the median of the per-pair ratios.")
    lines.append("")
    srcs = [f"{m}: {r['torch_source']}" + (f" (max |torch - ORT| {r['torch_max_abs_vs_ort']:.1e})" if r.get("torch_max_abs_vs_ort") is not None else "")
            for m, r in res["models"].items() if r.get("torch_source")]
    if srcs:
        lines += ["Torch weights: " + "; ".join(srcs) + ".", ""]
    lines += _sessions(res)
    lines.append("## int8 dynamic quantisation (1 thread)")
    lines.append("")
    rows = []
    for mid, r in res["models"].items():
        q = r.get("int8")
        if not q:
            continue
        if "error" in q:
            rows.append([mid, None, None, None, None, None, q["error"]])
        else:
            rows.append([mid, r["ort"].get("1", {}).get("p50_ms"), q["p50_ms"], q["p99_ms"], q["max_abs_trajectory_rad"], q["max_contact_shift_mm"],
                         f"{q['n_inputs_compared']} golden test inputs, {q['size_bytes'] / 1e3:.0f} kB"])
    lines.append(markdown_table(["model", "fp32 p50 ms", "int8 p50 ms", "int8 p99 ms", "max |dq| rad", "max contact shift mm", "note"], rows))
    lines.append("")
    rows = []
    for mid, r in res["models"].items():
        q = r.get("int8_static")
        if not q:
            continue
        if "error" in q:
            rows.append([mid] + [None] * 7 + [q["error"]])
            continue
        sh = q["contact_shift_mm"]
        rows.append([mid, q["fp32"]["p50_ms"], q["fp32"]["p90_ms"], q["int8"]["p50_ms"], q["int8"]["p90_ms"], q["speedup"],
                     sh["p50"], sh["max"], f"{'default-worthy' if q['default_ok'] else 'not the default'} (bar: >= "
                     f"{TARGETS_12['int8_speedup']:g}x and <= {TARGETS_12['int8_contact_mm']:g} mm); {q['calibration_frames']} "
                     f"calibration / {q['held_out_frames']} held-out frames"])
    if rows:
        fr = next((r["int8_static"].get("frames") for r in res["models"].values() if (r.get("int8_static") or {}).get("frames")), None)
        lines += ["## int8 static QDQ vs fp32 (the shipped graph), 1 thread, alternated calls", ""]
        if fr:
            lines += [f"Calibration frames: {fr['calibration']}; held-out frames: {fr['held_out']}. Contact shift = forward kinematics "
                      "of the last trajectory sample, int8 vs fp32, per held-out frame.", ""]
        lines.append(markdown_table(["model", "fp32 p50 ms", "fp32 p90 ms", "int8 p50 ms", "int8 p90 ms", "speedup",
                                     "contact shift p50 mm", "contact shift max mm", "verdict"], rows))
        lines.append("")
    lines.append(f"## Pipeline (model `{res.get('plan_model')}`)")
    lines.append("")
    rows = []
    s = res.get("safety")
    if s and "error" not in s:
        rows.append(["safety stage alone (make_safe)", s["p50_ms"], s["p99_ms"], f"<= {TARGETS_12['safety_rtp_ms']:g} ms (issue 12)",
                     f"{s['samples_1khz']} samples at 1 kHz; p90 {s.get('p90_ms', float('nan')):.1f} ms"])
        for k, v in s["stages"].items():
            rows.append([f"  stage {k}", v["p50_ms"], v["p99_ms"], "-", f"p90 {v.get('p90_ms', float('nan')):.2f} ms"])
    elif s:
        rows.append(["safety stage alone", None, None, "-", s["error"]])
    if res.get("scene_from_depth"):
        sd = res["scene_from_depth"]
        rows.append(["scene from depth", sd["p50_ms"], sd["p99_ms"], f"<= {TARGETS_12['scene_from_depth_ms']:g} ms (issue 12)",
                     f"once per frame; p90 {sd['p90_ms']:.1f} ms"])
        for part, v in (res.get("scene_from_depth_parts") or {}).items():
            rows.append([f"  {part}", v["p50_ms"], v["p99_ms"], "-", f"p90 {v['p90_ms']:.1f} ms"])
    elif "scene_from_depth_ms" in res:
        rows.append(["scene from depth", res["scene_from_depth_ms"], None, "-", "once per frame"])
    pc = res.get("perceive")
    if pc:
        rows.append(["warm Planner.perceive (incl. the frame gate)", pc.get("p50_ms"), pc.get("p99_ms"), "-",
                     pc.get("error", "once per frame, shared by an exam's segments")])
        for part, v in (res.get("perceive_parts") or {}).items():  # each step alone, then the model's input and run
            rows.append([f"  {part}", v["p50_ms"], v["p99_ms"], "-", f"p90 {v['p90_ms']:.2f} ms"])
    t12 = TARGETS_12
    for k, v in (res.get("warm_plan") or {}).items():
        task, th = k.split("/")
        target = (f"<= {t12['warm_plan_rtp_ms']:g} ms (issue 12); < {tg['warm_plan_p50_ms']:g} ms p50 before" if task == "rtp"
                  else f"<= {t12['warm_plan_wpp_ms']:g} ms (issue 12)" if task == "wpp" else "-")
        rows.append([f"warm Planner.plan {task}, {th} thread(s)", v.get("p50_ms"), v.get("p99_ms"), target, v.get("error", "")])
    exam_target = f"<= {t12['warm_exam_s']:g} s (issue 12); < {tg['warm_exam_s']:g} s (issue 10)"
    for name, v in (res.get("warm_exam") or {}).items():
        if "error" in v:
            rows.append([f"warm exam (plan_exam), {name}", None, None, exam_target, v["error"]])
            continue
        cpu = "this process's CPU" if v.get("workers") else "CPU"
        rows.append([f"warm exam (plan_exam), {name}", v["wall"]["p50_ms"], v["wall"]["p99_ms"], exam_target,
                     f"{v['wedges']} wedges, {v['segments']} segments; {cpu} p50 {v['cpu']['p50_ms']:.0f} ms over {v['wall']['n']} calls"])
    c = res.get("cold_plan")
    if c:
        rows.append(["cold `deepmp-edge plan` wall", c["wall_s"] * 1e3, max(c["wall_s_all"]) * 1e3,
                     f"<= {t12['cold_plan_s']:g} s (issue 12); < {tg['cold_plan_s']:g} s before",
                     f"{len(c['wall_s_all'])} runs: " + ", ".join(f"{w:.2f}" for w in c["wall_s_all"]) + f" s; exit codes {c['exit_codes']}"
                     + (f"; {c['bytecode']}" if c.get("bytecode") else "")])
        rows.append(["cold plan peak RSS (MB)", c["peak_rss_mb"], None,
                     f"<= {t12['peak_rss_mb']:g} MB (issue 12); < {tg['peak_rss_mb']:g} MB before", "os.wait4 ru_maxrss of the child"])
    im = res.get("imports")
    if im:
        rows.append([f"import {im['modules']}", im["import_s"] * 1e3, None, "-",
                     "; ".join(f"{k} {v * 1e3:.0f} ms" for k, v in im["importtime_cumulative_s"].items())])
    lines.append(markdown_table(["what", "p50 ms", "p99 ms", "target", "note"], rows))
    lines.append("")
    si = res.get("safety_internals")
    if si:
        lines += ["## Safety stage internals: new beside the previous implementation (same run, calls alternated)", ""]
        rows = []
        for what, v in si.items():
            extra = {"collision": lambda v: f"{v['check_poses']} check poses; tier two got {v['tier_two']}; same checks: {v['same_checks']}",
                     "forward_kinematics": lambda v: f"{v['poses']} poses",
                     "contact_speed": lambda v: f"{v['phases']} phases",
                     "retime": lambda v: f"{v['grid']} gridpoints; plan {v['duration_s']} s vs {v['previous_duration_s']} s",
                     "promp_basis": lambda v: f"{v['samples']} samples"}[what](v)
            rows.append([what, v["new_label"], v["new"]["p50_ms"], v["new"]["p90_ms"], v["previous_label"], v["previous"]["p50_ms"],
                         v["previous"]["p90_ms"], v["previous"]["p50_ms"] / max(v["new"]["p50_ms"], 1e-9), extra])
        lines.append(markdown_table(["part", "new", "p50 ms", "p90 ms", "previous", "p50 ms", "p90 ms", "speedup", "note"], rows))
        lines.append("")
    lines += _targets_12(res)
    if res["notes"]:
        lines += ["## Notes", ""] + [f"- {n}" for n in res["notes"]] + [""]
    return "\n".join(lines)


def _sessions(res: dict) -> list[str]:
    """The session-option sweep: each option changed alone against the tuned session."""
    se = res.get("sessions") or {}
    if not se.get("sweeps"):
        return []
    lines = [f"## onnxruntime session options, one at a time (`{se['model']}`, calls alternated with the tuned session)", ""]
    cr = se.get("creation")
    if cr:
        lines += [f"Session creation ({cr['graph']}, median of {cr['repeats']}): {cr['tuned_onnx_ms']:.1f} ms from the .onnx with "
                  f"optimisation ALL; {cr['preoptimised_ort_format_ms']:.1f} ms from a pre-optimised ORT-format copy (not shipped: "
                  "the saving is a few ms of a cold plan and the NCHWc graph it stores is tied to the CPU it was optimised on).", ""]
    rows = []
    for th, sw in se["sweeps"].items():
        for name, v in sw["variants"].items():
            rows.append([name, int(th), v["change"], v["tuned"]["p50_ms"], v["tuned"]["cpu_p50_ms"], v["variant"]["p50_ms"],
                         v["variant"]["cpu_p50_ms"], v["ratio_wall"], f"[{v['ratio_wall_ci'][0]:.3f}, {v['ratio_wall_ci'][1]:.3f}]",
                         v["ratio_cpu"], f"[{v['ratio_cpu_ci'][0]:.3f}, {v['ratio_cpu_ci'][1]:.3f}]", v["max_abs_vs_tuned"]])
    lines.append(markdown_table(["variant", "threads", "change from the tuned session", "tuned p50 ms", "tuned CPU p50 ms", "variant p50 ms",
                                 "variant CPU p50 ms", "variant / tuned (wall)", "95 % CI", "variant / tuned (CPU)", "95 % CI",
                                 "max |out - tuned|"], rows))
    lines += ["", "Ratio > 1: the tuned setting is faster (bootstrap interval over the alternated pairs). CPU = process CPU time "
              "(all of onnxruntime's threads).", ""]
    return lines


def _targets_12(res: dict) -> list[str]:
    """Issue 12's targets beside this run's numbers (None where not measured)."""
    t = TARGETS_12
    wp = res.get("warm_plan") or {}
    rtp = min((v["p50_ms"] for k, v in wp.items() if k.startswith("rtp/") and "p50_ms" in v), default=None)
    wpp = min((v["p50_ms"] for k, v in wp.items() if k.startswith("wpp/") and "p50_ms" in v), default=None)
    c = res.get("cold_plan") or {}
    ex = [v["wall"]["p50_ms"] / 1e3 for v in (res.get("warm_exam") or {}).values() if "wall" in v]
    cnn = [r for r in res["models"].values() if r.get("model") in CNN_MODELS]
    # both sides single-threaded: with 2 threads on a loaded machine torch's spinning pool makes
    # the ratio meaningless
    speed = max((r["torch"]["1"].get("speedup_ort", 0) for r in cnn if "1" in r["torch"]), default=None)
    floor = min(((r["ort"]["1"]["p50_ms"] / r["floor_ms"]["1"]) for r in cnn if "1" in r["ort"] and r.get("floor_ms")), default=None)
    floor_sl = min((r["floor_same_load"]["1"]["model_over_floor_p50"] for r in cnn if "1" in (r.get("floor_same_load") or {})), default=None)
    st = [r["int8_static"] for r in res["models"].values() if r.get("int8_static") and "error" not in r["int8_static"]]
    rows = [
        ["safety stage RTP p50 ms", (res.get("safety") or {}).get("p50_ms"), f"<= {t['safety_rtp_ms']:g}"],
        ["scene from depth p50 ms", (res.get("scene_from_depth") or {}).get("p50_ms"), f"<= {t['scene_from_depth_ms']:g}"],
        ["warm plan RTP p50 ms", rtp, f"<= {t['warm_plan_rtp_ms']:g}"],
        ["warm plan WPP p50 ms", wpp, f"<= {t['warm_plan_wpp_ms']:g}"],
        ["warm exam p50 s", min(ex, default=None), f"<= {t['warm_exam_s']:g}"],
        ["cold plan s", c.get("wall_s"), f"<= {t['cold_plan_s']:g}"],
        ["cold plan peak RSS MB", c.get("peak_rss_mb"), f"<= {t['peak_rss_mb']:g}"],
        ["torch eager / ORT, 1 thread (best CNN)", speed, f">= {t['ort_vs_torch']:g}"],
        ["ORT / FLOP floor, 1 thread (best CNN)", floor, f"<= {t['ort_vs_floor']:g}"],
        ["ORT / same-load FLOP floor, 1 thread (best CNN)", floor_sl, f"<= {t['ort_vs_floor']:g}"],
        ["static int8 speedup (best)", max((q["speedup"] for q in st), default=None), f">= {t['int8_speedup']:g}"],
        ["static int8 contact shift max mm (best)", min((q["contact_shift_mm"]["max"] for q in st), default=None), f"<= {t['int8_contact_mm']:g}"],
    ]
    return ["## Issue 12 targets beside this run", "", markdown_table(["what", "measured", "target"], rows), ""]
