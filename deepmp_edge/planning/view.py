"""A self-contained, offline 3-D page of a plan file: the robot moving, the phantom, the contact path.

:func:`write_view` writes one HTML file with plotly.js inlined (from the installed ``plotly``
package: nothing is fetched when the page is opened). The scene, in the robot's base frame
(metres):

* the Panda's links as meshes (the collision meshes of ``example-robot-data`` and the finger
  boxes, as pinocchio places them), posed at every shown sample of the plan;
* the phantom as measured from a depth image (``depth``: the same skin mesh the safety stage
  checks against, :func:`deepmp_edge.safety.scene_from_depth`) and the table plane;
* the whole contact path (coloured by time), the nipple and target markers from the plan's task
  goals, and the contact point at the current time.

A slider scrubs through the plan and a play button runs it in real time; the link poses are
precomputed in Python (one 3x4 matrix per link and shown sample) and applied in the page, so the
file stays small (about 5 MB, most of it plotly.js).
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np

from deepmp_edge.core.camera import D435I, Intrinsics, camera_extrinsics
from deepmp_edge.core.robot import forward_kinematics, load_panda
from deepmp_edge.safety.plan_io import plan_arrays, plan_metadata
from deepmp_edge.safety.scene import scene_from_depth

__all__ = ["robot_meshes", "link_poses", "view_data", "write_view", "MAX_FRAMES"]

#: Most plan samples shown (evenly spaced in time, the last one always included).
MAX_FRAMES = 240
_LINK_COLOUR = "#e8e8ec"
_HAND_COLOUR = "#55585e"
_SKIN_COLOUR = "#f2c4a8"


def _read_stl(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) and faces (F, 3) of a binary or ASCII STL file (vertices deduplicated)."""
    data = Path(path).read_bytes()
    tris = None
    if len(data) >= 84:
        (n,) = struct.unpack_from("<I", data, 80)
        if 84 + 50 * n == len(data):
            rec = np.frombuffer(data, dtype=np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")]), count=n, offset=84)
            tris = rec["v"].astype(np.float64)
    if tris is None:  # ASCII
        vals = [list(map(float, line.split()[1:4])) for line in data.decode(errors="replace").splitlines() if line.strip().startswith("vertex")]
        tris = np.asarray(vals, dtype=np.float64).reshape(-1, 3, 3)
    flat = np.round(tris.reshape(-1, 3), 7)
    verts, inv = np.unique(flat, axis=0, return_inverse=True)
    return verts, inv.reshape(-1, 3)


def _box(half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    s = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float) * half
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return s, f


def robot_meshes() -> list[dict]:
    """The Panda's collision geometry as meshes in each object's own frame.

    Returns
    -------
    list of dict ``{"name", "vertices" (V, 3), "faces" (F, 3), "colour"}``, in the order of
    ``load_panda().collision.geometryObjects`` (meshes and boxes; other primitives are skipped)
    """
    panda = load_panda()
    out = []
    for g in panda.collision.geometryObjects:
        kind = type(g.geometry).__name__
        if kind.startswith("BVHModel") and g.meshPath:
            v, f = _read_stl(Path(g.meshPath))
            v = v * np.asarray(g.meshScale, dtype=float)
        elif kind == "Box":
            v, f = _box(np.asarray(g.geometry.halfSide, dtype=float))
        else:
            continue
        colour = _HAND_COLOUR if ("hand" in g.name or "finger" in g.name) else _LINK_COLOUR
        out.append({"name": g.name, "vertices": v, "faces": f, "colour": colour, "index": len(out), "geom": g.name})
    return out


def link_poses(q: np.ndarray, names: list[str]) -> np.ndarray:
    """Placements (N, G, 3, 4) in the base frame of the named collision objects at configurations q (N, 7)."""
    import pinocchio as pin

    panda = load_panda()
    model, gm = panda.model, panda.collision
    data, gd = model.createData(), pin.GeometryData(gm)
    ids = [gm.getGeometryId(n) for n in names]
    out = np.empty((len(q), len(ids), 3, 4))
    for k, qk in enumerate(np.asarray(q, dtype=float)):
        pin.forwardKinematics(model, data, qk)
        pin.updateGeometryPlacements(model, data, gm, gd)
        for j, gid in enumerate(ids):
            m = gd.oMg[gid]
            out[k, j, :, :3] = m.rotation
            out[k, j, :, 3] = m.translation
    return out


def _goals(meta: dict) -> list[dict]:
    segs = meta.get("segments") or [meta]
    return [s["task_goal"] for s in segs if isinstance(s, dict) and isinstance(s.get("task_goal"), dict)]


def view_data(
    plan: dict,
    depth: np.ndarray | None = None,
    intr: Intrinsics = D435I,
    extrinsics: np.ndarray | None = None,
    max_frames: int = MAX_FRAMES,
) -> dict:
    """Everything the page draws, as JSON-ready lists (see the module docstring).

    Parameters
    ----------
    plan : a validated plan-file dict (:func:`deepmp_edge.safety.plan_io.read_plan`)
    depth : (H, W) metres, optional: the frame the plan was made from (phantom and table)
    """
    arr = plan_arrays(plan)
    t, q = np.asarray(arr.t, dtype=float), np.asarray(arr.q, dtype=float)
    meta = plan_metadata(plan)
    n = len(t)
    idx = np.unique(np.r_[np.linspace(0, n - 1, min(n, max_frames)).round().astype(int), n - 1])
    meshes = robot_meshes()
    poses = link_poses(q[idx], [m["geom"] for m in meshes])
    path_idx = np.unique(np.r_[np.arange(0, n, max(1, n // 1500)), n - 1])
    contact, _ = forward_kinematics(q[path_idx])
    frame_contact, _ = forward_kinematics(q[idx])
    scene = None
    if depth is not None:
        ext = camera_extrinsics() if extrinsics is None else np.asarray(extrinsics, dtype=float)
        scene = scene_from_depth(np.asarray(depth, dtype=np.float32), intr, ext)
    r4 = lambda a: np.round(np.asarray(a, dtype=float), 4).tolist()  # noqa: E731 (0.1 mm)
    data = {
        "title": f"{meta.get('task', 'plan')} plan by {meta.get('model', '?')}: {t[-1]:.2f} s, {n} samples at 1 kHz, "
        + ("SAFE" if (meta.get("safety_report") or {}).get("passed") else "not passed"),
        "t": r4(t[idx]),
        "links": [{"name": m["name"], "colour": m["colour"], "v": r4(m["vertices"]), "f": np.asarray(m["faces"]).tolist()} for m in meshes],
        "poses": np.round(poses, 5).reshape(len(idx), len(meshes), 12).tolist(),
        "path": {"t": r4(t[path_idx]), "p": r4(contact)},
        "contact": r4(frame_contact),
        "goals": _goals(meta),
        "phantom": None,
        "table": None,
    }
    if scene is not None:
        data["table"] = float(scene.table_height)
        if scene.has_phantom:
            data["phantom"] = {"v": r4(scene.phantom_vertices), "f": np.asarray(scene.phantom_faces).tolist()}
    return data


_PAGE = """<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>__TITLE__</title>
<style>
 body { margin: 0; font-family: sans-serif; background: #fafafa; }
 #bar { display: flex; align-items: center; gap: 12px; padding: 8px 14px; background: #fff; border-bottom: 1px solid #ddd; }
 #bar h1 { font-size: 15px; margin: 0 12px 0 0; font-weight: 600; }
 #scrub { flex: 1; }
 #time { font-variant-numeric: tabular-nums; width: 150px; }
 #plot { width: 100vw; height: calc(100vh - 52px); }
</style>
<script>__PLOTLY__</script>
</head><body>
<div id="bar"><h1>__TITLE__</h1>
 <button id="play" type="button">&#9654; play</button>
 <input id="scrub" type="range" min="0" max="0" value="0" step="1" aria-label="time">
 <span id="time">t = 0.000 s</span></div>
<div id="plot"></div>
<script id="viewdata" type="application/json">__DATA__</script>
<script>
(function () {
  const D = JSON.parse(document.getElementById("viewdata").textContent);
  const div = document.getElementById("plot");
  const nL = D.links.length, traces = [];
  function placed(link, k) {
    const m = D.poses[k][link], v = D.links[link].v, x = [], y = [], z = [];
    for (const p of v) {
      x.push(m[0] * p[0] + m[1] * p[1] + m[2] * p[2] + m[3]);
      y.push(m[4] * p[0] + m[5] * p[1] + m[6] * p[2] + m[7]);
      z.push(m[8] * p[0] + m[9] * p[1] + m[10] * p[2] + m[11]);
    }
    return [x, y, z];
  }
  for (let i = 0; i < nL; i++) {
    const L = D.links[i], xyz = placed(i, 0);
    traces.push({type: "mesh3d", name: L.name, x: xyz[0], y: xyz[1], z: xyz[2],
      i: L.f.map(f => f[0]), j: L.f.map(f => f[1]), k: L.f.map(f => f[2]),
      color: L.colour, flatshading: true, showlegend: false, hoverinfo: "name",
      lighting: {ambient: 0.55, diffuse: 0.8, specular: 0.2}});
  }
  const P = D.path.p;
  traces.push({type: "scatter3d", mode: "lines", name: "contact path", x: P.map(p => p[0]), y: P.map(p => p[1]),
    z: P.map(p => p[2]), line: {width: 6, color: D.path.t, colorscale: "Viridis", showscale: false}});
  if (D.phantom) {
    const V = D.phantom.v, F = D.phantom.f;
    traces.push({type: "mesh3d", name: "phantom (from depth)", x: V.map(p => p[0]), y: V.map(p => p[1]), z: V.map(p => p[2]),
      i: F.map(f => f[0]), j: F.map(f => f[1]), k: F.map(f => f[2]), color: "__SKIN__", opacity: 0.85,
      showlegend: true, lighting: {ambient: 0.6, diffuse: 0.7}});
  }
  if (D.table !== null) {
    const h = D.table;
    traces.push({type: "mesh3d", name: "table", x: [-0.2, 0.9, 0.9, -0.2], y: [-0.5, -0.5, 0.5, 0.5], z: [h, h, h, h],
      i: [0, 0], j: [1, 2], k: [2, 3], color: "#b9a88f", opacity: 0.35, showlegend: true, hoverinfo: "skip"});
  }
  const nip = [], tgt = [];
  for (const g of D.goals) { if (g.task === "rtp") nip.push(g.goal); else { if (g.start) nip.push(g.start); tgt.push(g.goal); } }
  if (nip.length) traces.push({type: "scatter3d", mode: "markers", name: "nipple", x: nip.map(p => p[0]), y: nip.map(p => p[1]),
    z: nip.map(p => p[2]), marker: {size: 7, color: "#ffd400", line: {color: "#000", width: 1}}});
  if (tgt.length) traces.push({type: "scatter3d", mode: "markers", name: "WPP target", x: tgt.map(p => p[0]), y: tgt.map(p => p[1]),
    z: tgt.map(p => p[2]), marker: {size: 6, symbol: "x", color: "#d62728"}});
  const cIdx = traces.length, C = D.contact;
  traces.push({type: "scatter3d", mode: "markers", name: "contact point now", x: [C[0][0]], y: [C[0][1]], z: [C[0][2]],
    marker: {size: 5, color: "#d62728"}});
  const layout = {margin: {l: 0, r: 0, t: 0, b: 0}, showlegend: true, legend: {x: 0.01, y: 0.98},
    scene: {aspectmode: "data", xaxis: {title: "x (m)"}, yaxis: {title: "y (m)"}, zaxis: {title: "z (m)"},
      camera: {eye: {x: 1.3, y: -1.5, z: 0.9}}}, uirevision: "keep"};
  const hash = /[#&]t=([0-9.]+)/.exec(location.hash);  // plan.html#t=2.5 opens at t = 2.5 s
  Plotly.newPlot(div, traces, layout, {responsive: true, displaylogo: false}).then(function () {
    if (hash) { let k = 0; while (k < D.t.length - 1 && D.t[k + 1] <= +hash[1]) k++; scrub.value = k; show(k); }
    document.title = "ready: " + document.title;
  });
  const scrub = document.getElementById("scrub"), label = document.getElementById("time"), play = document.getElementById("play");
  scrub.max = D.t.length - 1;
  const linkIdx = [...Array(nL).keys()];
  function show(k) {
    const xs = [], ys = [], zs = [];
    for (let i = 0; i < nL; i++) { const xyz = placed(i, k); xs.push(xyz[0]); ys.push(xyz[1]); zs.push(xyz[2]); }
    Plotly.restyle(div, {x: xs, y: ys, z: zs}, linkIdx);
    Plotly.restyle(div, {x: [[C[k][0]]], y: [[C[k][1]]], z: [[C[k][2]]]}, [cIdx]);
    label.textContent = "t = " + D.t[k].toFixed(3) + " s";
  }
  scrub.addEventListener("input", () => show(+scrub.value));
  let timer = null, t0 = 0, s0 = 0;
  function tick(now) {
    const elapsed = (now - t0) / 1000 + D.t[s0];
    let k = +scrub.value;
    while (k < D.t.length - 1 && D.t[k + 1] <= elapsed) k++;
    if (k !== +scrub.value) { scrub.value = k; show(k); }
    if (k >= D.t.length - 1) { stop(); return; }
    timer = requestAnimationFrame(tick);
  }
  function stop() { if (timer) cancelAnimationFrame(timer); timer = null; play.innerHTML = "&#9654; play"; }
  play.addEventListener("click", () => {
    if (timer) { stop(); return; }
    if (+scrub.value >= D.t.length - 1) { scrub.value = 0; show(0); }
    s0 = +scrub.value; t0 = performance.now(); play.innerHTML = "&#10074;&#10074; pause"; timer = requestAnimationFrame(tick);
  });
})();
</script></body></html>
"""


def write_view(path: str | Path, plan: dict, depth: np.ndarray | None = None, **kwargs: object) -> Path:
    """Write the page of :func:`view_data` to ``path`` (atomically); returns the path."""
    import html  # here, not at the top: html.entities is ~7 ms of every cold CLI start

    import plotly.offline

    data = view_data(plan, depth, **kwargs)
    payload = json.dumps(data, separators=(",", ":")).replace("</", "<\\/")  # safe inside <script>
    page = _PAGE.replace("__TITLE__", html.escape(data["title"])).replace("__SKIN__", _SKIN_COLOUR)
    head, tail = page.split("__DATA__")
    head = head.replace("__PLOTLY__", plotly.offline.get_plotlyjs().replace("</script", "<\\/script"))
    page = head + payload + tail
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(page, encoding="utf-8")
    tmp.replace(out)
    return out
