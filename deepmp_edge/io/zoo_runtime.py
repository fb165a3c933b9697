"""Runtime graphs of the zoo: exact rewrites of a model's ONNX graph that onnxruntime does not make
itself, written beside the model and named in the manifest (``manifest["runtime_graphs"][model_id]``).

The rewrite (:func:`polyphase_upsample_conv`): a nearest 2x ``Resize`` followed by a 3x3 ``Conv``
(pad 1, stride 1) whose output channels are not a multiple of 4. onnxruntime's NCHWc layout
(the fast x86 convolution) takes only such multiples, so the autoencoder's last decoder layer
(16 -> 3 channels at 256x256, a quarter of the model's FLOPs) ran as a plain im2col convolution
over the upsampled map: the slowest node by far (measured: ~60 % of a call). The rewrite computes
the same convolution on the low-resolution map, one 2x2 kernel per output phase (a, b) in {0,1}^2
packed into one 3x3 kernel with 4x the output channels, then interleaves the phases with
``DepthToSpace`` (DCR):

    conv3x3(up2(x))[2i+a, 2j+b] = sum over the two low-res rows/cols the phase's 3 taps fall on

Row kernel of phase 0: [w0, w1 + w2] at offsets (-1, 0); phase 1: [w0 + w1, w2] at (0, +1)
(same for columns). Zero padding of the upsampled map is zero padding of the low-res map, so the
result is exact up to float summation order (measured max |diff| 6e-8 on the reconstruction, the
model's outputs identical to 1e-7); moving the decoder's Sigmoid before the interleave (so that
onnxruntime fuses it into the conv) measured no faster and is not done. Convolutions whose channels are already a multiple of 4 are left
alone (rewriting them measured slower: the extra ``DepthToSpace`` breaks the NCHWc chain).

The second rewrite (:func:`phase_space_ood`) removes that interleave where only the OOD score
reads it: ``ood_score = mean((sigmoid(DepthToSpace(p)) - image)^2)`` is a mean over every element,
and ``DepthToSpace`` (DCR) only permutes elements, so it equals
``mean((sigmoid(p) - SpaceToDepth(image))^2)`` (``SpaceToDepth`` is the inverse permutation of
DCR ``DepthToSpace``). The reconstruction stays in the phase layout; the Sigmoid becomes the
polyphase conv's fused activation; the image (3 channels, not the decoder's 12 phases) is
permuted instead, and the three chained ``ReduceMean`` become one. Exact up to float summation
order (measured |diff| of the score <= 3e-8 on held-out frames); measured ~6 % less time per call
of the CNN models (``benchmarks/results/quantize.md``).

Building needs the ``onnx`` package (the train extra) and runs where the zoo is built
(``python -m deepmp_edge.io.zoo_runtime [--zoo DIR]``); the robot only reads the result. The
record is ``{"file", "sha256", "size_bytes", "source_sha256", "rewrites", "max_abs_vs_source"}``;
:func:`deepmp_edge.io.zoo.load_model` uses the runtime file only while ``source_sha256`` is the
card's own ``sha256`` (a retrained model falls back to its own file until this is re-run), and
sha-checks it like the model itself. The manifest must be re-signed afterwards
(``deepmp-edge zoo sign``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from deepmp_edge.io.files import write_json
from deepmp_edge.io.zoo import ZOO_DIR, load_golden, load_manifest, session_options, sha256_file, within_tolerance

__all__ = ["phase_kernel", "polyphase_upsample_conv", "phase_space_ood", "build_runtime_graph", "build_runtime_graphs", "RUNTIME_SUFFIX"]

#: File name of a model's runtime graph: ``<model_id>`` + this.
RUNTIME_SUFFIX = ".runtime.onnx"


def phase_kernel(w: np.ndarray) -> np.ndarray:
    """The 3x3 kernel of a nearest-2x-upsample-then-3x3-conv on the low-resolution map.

    Parameters
    ----------
    w : array, shape (Co, Ci, 3, 3), the convolution on the upsampled map

    Returns
    -------
    k : array, shape (4 Co, Ci, 3, 3), float32: output channel ``(2 a + b) Co + c`` is phase
        (a, b) of channel c (``DepthToSpace`` DCR order), each phase a 2x2 kernel (summed in float64)
        placed at low-res offsets (-1, 0) for phase 0 and (0, +1) for phase 1.
    """
    w = np.asarray(w, dtype=np.float64)
    co = w.shape[0]
    fold = {0: lambda k, ax: np.stack([np.take(k, 0, ax), np.take(k, 1, ax) + np.take(k, 2, ax)], ax),
            1: lambda k, ax: np.stack([np.take(k, 0, ax) + np.take(k, 1, ax), np.take(k, 2, ax)], ax)}
    out = np.zeros((4 * co, w.shape[1], 3, 3))
    for a in (0, 1):
        for b in (0, 1):
            k2 = fold[b](fold[a](w, 2), 3)  # (Co, Ci, 2, 2)
            p = 2 * a + b
            out[p * co:(p + 1) * co, :, a:a + 2, b:b + 2] = k2
    return out.astype(np.float32)


def _attrs(node) -> dict:
    from onnx import helper

    return {a.name: helper.get_attribute_value(a) for a in node.attribute}


def _indexed_copy(model):
    """A copy of ``model`` to rewrite, and what the rewrites look up in it: (model, its graph, the
    nodes reading each tensor name, the graph's output names, ``value(name)``: an initializer's
    or a Constant node's array, else None)."""
    import onnx
    from onnx import numpy_helper

    m = onnx.ModelProto()
    m.CopyFrom(model)
    g = m.graph
    inits = {i.name: i for i in g.initializer}
    consts = {n.output[0]: n for n in g.node if n.op_type == "Constant"}
    consumers: dict[str, list] = {}
    for n in g.node:
        for i in n.input:
            consumers.setdefault(i, []).append(n)

    def value(name: str):
        if name in inits:
            return numpy_helper.to_array(inits[name])
        if name in consts:
            return numpy_helper.to_array(_attrs(consts[name])["value"])
        return None

    return m, g, consumers, {o.name for o in g.output}, value


def _with_nodes(m, nodes: list):
    """``m`` (rewritten in place) with graph nodes ``nodes``, the initializers no node reads any
    more dropped, and the ONNX checker passed."""
    import onnx

    g = m.graph
    del g.node[:]
    g.node.extend(nodes)
    used = {i for nd in g.node for i in nd.input}
    keep = [i for i in g.initializer if i.name in used]
    del g.initializer[:]
    g.initializer.extend(keep)
    onnx.checker.check_model(m)
    return m


def polyphase_upsample_conv(model, min_channels_multiple: int = 4):
    """Rewrite every nearest 2x ``Resize`` -> 3x3 ``Conv`` pair (module docstring) whose conv has
    output channels not a multiple of ``min_channels_multiple``; returns (new model, names of the
    rewritten convs). The input model is not changed."""
    from onnx import helper, numpy_helper

    m, g, consumers, graph_outputs, value = _indexed_copy(model)

    new_nodes, skip, done = [], set(), []
    for n in g.node:
        if id(n) in skip:
            continue
        conv = consumers.get(n.output[0], [None])[0] if n.op_type == "Resize" and len(n.output) == 1 else None
        ok = conv is not None and conv.op_type == "Conv" and len(consumers[n.output[0]]) == 1 and n.output[0] not in graph_outputs
        if ok:
            ra, ca = _attrs(n), _attrs(conv)
            scales = value(n.input[2]) if len(n.input) > 2 and n.input[2] else None
            w = value(conv.input[1])
            ok = (ra.get("mode", b"nearest") == b"nearest" and ra.get("coordinate_transformation_mode") == b"asymmetric"
                  and ra.get("nearest_mode", b"round_prefer_floor") == b"floor"
                  and (len(n.input) < 4 or not n.input[3])
                  and scales is not None and [float(s) for s in scales] == [1.0, 1.0, 2.0, 2.0]
                  and w is not None and w.ndim == 4 and w.shape[2:] == (3, 3)
                  and list(ca.get("kernel_shape", [3, 3])) == [3, 3] and list(ca.get("pads", [0] * 4)) == [1, 1, 1, 1]
                  and list(ca.get("strides", [1, 1])) == [1, 1] and list(ca.get("dilations", [1, 1])) == [1, 1]
                  and ca.get("group", 1) == 1 and ca.get("auto_pad", b"NOTSET") in (b"NOTSET", b"")
                  and w.shape[0] % min_channels_multiple != 0)
        if not ok:
            new_nodes.append(n)
            continue
        co = w.shape[0]
        bias = value(conv.input[2]) if len(conv.input) > 2 and conv.input[2] else np.zeros(co, np.float32)
        wn, bn, o = f"{conv.name}_polyphase_w", f"{conv.name}_polyphase_b", f"{conv.name}_polyphase"
        g.initializer.extend([numpy_helper.from_array(phase_kernel(w), wn),
                              numpy_helper.from_array(np.tile(np.asarray(bias, np.float32), 4), bn)])
        new_nodes.append(helper.make_node("Conv", [n.input[0], wn, bn], [o], name=o, kernel_shape=[3, 3], pads=[1, 1, 1, 1]))
        new_nodes.append(helper.make_node("DepthToSpace", [o], [conv.output[0]], name=f"{conv.name}_phases", blocksize=2, mode="DCR"))
        skip.add(id(conv))
        done.append(conv.name)
    return _with_nodes(m, new_nodes), done


def _reduced_axes(nodes: list, value) -> tuple[list, object] | None:
    """Follow a chain of ``ReduceMean`` (keepdims 0) from a rank-4 tensor: the nodes and the
    final node when together they reduce axes 1, 2 and 3 (the last axis at each step, or all three
    in one node), else None."""
    rank, chain = 4, []
    for n in nodes:
        a = _attrs(n)
        axes = value(n.input[1]) if len(n.input) > 1 and n.input[1] else a.get("axes")
        if axes is None or a.get("keepdims", 1) != 0 or a.get("noop_with_empty_axes", 0) != 0:
            return None
        axes = sorted(int(x) % rank for x in np.atleast_1d(axes))
        if axes != list(range(rank - len(axes), rank)) or rank - len(axes) < 1:
            return None
        rank -= len(axes)
        chain.append(n)
        if rank == 1:
            return chain, n
    return None


def phase_space_ood(model):
    """Rewrite ``DepthToSpace(DCR, 2) -> Sigmoid -> Sub(., x) -> Pow(., 2) -> ReduceMean`` over
    axes 1-3 (the autoencoder's OOD score; module docstring) into ``Sigmoid -> Sub(.,
    SpaceToDepth(x)) -> Pow -> ReduceMean(axes 1, 2, 3)``, where nothing else reads the
    interleaved reconstruction. Returns (new model, names of the rewritten DepthToSpace nodes);
    the input model is not changed."""
    from onnx import helper, numpy_helper

    m, g, consumers, graph_outputs, value = _indexed_copy(model)
    # the compared tensor must be a graph input of static even (C, H, W): no broadcasting
    dims = {i.name: [d.dim_value if d.HasField("dim_value") else None for d in i.type.tensor_type.shape.dim] for i in g.input}
    images = {k for k, d in dims.items() if len(d) == 4 and None not in d[1:] and d[2] % 2 == 0 and d[3] % 2 == 0}

    def only(name: str, op: str):
        c = consumers.get(name, [])
        return c[0] if len(c) == 1 and c[0].op_type == op and name not in graph_outputs else None

    replace: dict[int, list] = {}
    drop, done = set(), []
    for d2s in [n for n in g.node if n.op_type == "DepthToSpace"]:
        a = _attrs(d2s)
        if a.get("blocksize") != 2 or a.get("mode", b"DCR") != b"DCR":
            continue
        sig = only(d2s.output[0], "Sigmoid")
        sub = sig and only(sig.output[0], "Sub")
        if sub is None or sub.input[0] != sig.output[0] or sub.input[1] not in images:
            continue
        pw = only(sub.output[0], "Pow")
        if pw is None or pw.input[0] != sub.output[0] or value(pw.input[1]) is None or float(value(pw.input[1])) != 2.0:
            continue
        chain, cur = [], pw
        while True:
            nxt = only(cur.output[0], "ReduceMean")
            if nxt is None:
                break
            chain.append(nxt)
            cur = nxt
        found = _reduced_axes(chain, value)
        if found is None:
            continue
        used, last = found
        tag = d2s.name or d2s.output[0]
        axes = f"{tag}_ood_axes"
        g.initializer.append(numpy_helper.from_array(np.array([1, 2, 3], np.int64), axes))
        replace[id(d2s)] = [
            helper.make_node("Sigmoid", [d2s.input[0]], [f"{tag}_phase_sigmoid"], name=f"{tag}_phase_sigmoid"),
            helper.make_node("SpaceToDepth", [sub.input[1]], [f"{tag}_phase_image"], name=f"{tag}_phase_image", blocksize=2),
            helper.make_node("Sub", [f"{tag}_phase_sigmoid", f"{tag}_phase_image"], [f"{tag}_phase_diff"], name=f"{tag}_phase_diff"),
            helper.make_node("Pow", [f"{tag}_phase_diff", pw.input[1]], [f"{tag}_phase_sq"], name=f"{tag}_phase_sq"),
            helper.make_node("ReduceMean", [f"{tag}_phase_sq", axes], [last.output[0]], name=f"{tag}_phase_mean", keepdims=0),
        ]
        drop |= {id(sig), id(sub), id(pw)} | {id(n) for n in used}
        done.append(tag)
    if not done:
        return m, []
    nodes = []
    for n in g.node:
        if id(n) in replace:
            nodes.extend(replace[id(n)])
        elif id(n) not in drop:
            nodes.append(n)
    return _with_nodes(m, nodes), done


def build_runtime_graph(model_id: str, card: dict, zoo_dir: Path, tol: float = 1e-5) -> dict | None:
    """Write ``zoo_dir/<model_id>.runtime.onnx`` and return its card record (None when no rewrite
    applies). Its outputs on the golden inputs must match the model's own within ``tol``
    (:func:`deepmp_edge.io.zoo.within_tolerance`), else ValueError."""
    import onnx
    import onnxruntime as ort

    zoo_dir = Path(zoo_dir)
    src = zoo_dir / card["file"]
    if sha256_file(src) != card["sha256"]:
        raise ValueError(f"{src}: sha256 differs from the card (build runtime graphs on a consistent zoo only)")
    new, done = polyphase_upsample_conv(onnx.load(str(src)))
    if not done:
        return None
    new, tails = phase_space_ood(new)
    done = [f"polyphase_upsample_conv: {n}" for n in done] + [f"phase_space_ood: {n}" for n in tails]
    dst = zoo_dir / f"{model_id}{RUNTIME_SUFFIX}"
    data = new.SerializeToString()
    inputs, _ = load_golden(card, zoo_dir)
    feed = {k: np.ascontiguousarray(v, np.float32) for k, v in inputs.items()}
    a = ort.InferenceSession(str(src), session_options(1), providers=["CPUExecutionProvider"])
    b = ort.InferenceSession(data, session_options(1), providers=["CPUExecutionProvider"])
    names = [o.name for o in a.get_outputs()]
    worst = 0.0
    for name, x, y in zip(names, a.run(names, feed), b.run(names, feed)):
        d = float(np.max(np.abs(x.astype(np.float64) - y))) if x.size else 0.0
        if not within_tolerance(d, x, tol):
            raise ValueError(f"{model_id}: the runtime graph's {name} differs from the model's by {d:.2e}")
        worst = max(worst, d)
    dst.write_bytes(data)
    return {"file": dst.name, "sha256": sha256_file(dst), "size_bytes": dst.stat().st_size, "source_sha256": card["sha256"],
            "rewrites": done, "max_abs_vs_source": worst}


def build_runtime_graphs(zoo_dir: Path, model_ids: list[str] | None = None) -> dict:
    """Build the runtime graph of each model (default: all) and record it in the manifest's
    ``runtime_graphs`` (beside the cards, which stay as they are: each is also embedded in its
    ``.onnx``); the manifest is re-read right before writing and only those entries change. The
    manifest must then be re-signed. Returns {model_id: record or None}."""
    zoo_dir = Path(zoo_dir)
    cards = load_manifest(zoo_dir, check_signature=False)["models"]
    records = {mid: build_runtime_graph(mid, cards[mid], zoo_dir) for mid in (model_ids or sorted(cards))}
    path = zoo_dir / "manifest.json"
    manifest = json.loads(path.read_text())
    graphs = manifest.setdefault("runtime_graphs", {})
    for mid, rec in records.items():
        card = manifest["models"].get(mid)
        if card is None or (rec is not None and card["sha256"] != rec["source_sha256"]):
            continue  # changed meanwhile: leave it to the next run
        if rec is None:
            graphs.pop(mid, None)
        else:
            graphs[mid] = rec
    manifest["runtime_graphs"] = dict(sorted(graphs.items()))
    write_json(path, manifest)
    return records


def _main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(description="Build the zoo's runtime graphs (then re-sign: deepmp-edge zoo sign).")
    ap.add_argument("--zoo", type=Path, default=ZOO_DIR)
    ap.add_argument("models", nargs="*")
    args = ap.parse_args(argv)
    for mid, rec in build_runtime_graphs(args.zoo, args.models or None).items():
        print(f"{mid}: " + ("no rewrite applies" if rec is None else f"{rec['file']} ({', '.join(rec['rewrites'])}; max |diff| {rec['max_abs_vs_source']:.1e})"))
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
