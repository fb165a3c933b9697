"""Calibrate the zoo models' autoencoder gates on fresh in-domain task frames (issue 10).

Each zoo model refuses an image whose autoencoder reconstruction error is above its card's
``ood.threshold`` (:meth:`deepmp_edge.planning.planner.Planner.predict`). Training set that
threshold at the 99.5th percentile of the training split's errors, a sample of a few hundred that
the autoencoder was fitted on: it refused about 1 % of fresh in-domain frames, the largest share
of the reach's refusals on the task benchmark (seed 315: 2 of 3). This module sets it the way
:mod:`deepmp_edge.bench.frame_gate` sets the frame gate's: the split-conformal ``quantile`` of the
scores of fresh frames the autoencoder never saw.

Frames: ``--frames`` scenes drawn by the task benchmark's own sampler
(:func:`deepmp_edge.bench.task.draw_task_scene`, the training domain), alternately an exam
scene (the phantom at one of the WPP set-ups I-IV) and a reach scene (anywhere in regions A-D),
from the seed :data:`CALIBRATION_SEED` (never used by a benchmark or in development). A frame
the planner refuses before any model runs (perception, consistency, the frame gate) never
reaches an autoencoder gate and is left out, counted.

The statistic of a frame is what the planner would ask of the model on it:

- RTP: the score of the frame (one prediction per reach);
- WPP: the largest score over every input an exam may feed the model on that frame: the seven
  wedges' targets at the first end and at each shorter end the wedge search tries
  (``PlanningConfig.wedge_end_retreat_steps``), so an in-domain exam is refused by the WPP gate
  with probability at most ``1 - quantile``, not each of its up to 28 predictions.

The threshold is the :func:`~deepmp_edge.core.frame_ood.conformal_rank`-th smallest of the
frames' statistics; the entry records its conformal false-refusal rate (expectation and 95 %
interval of the Beta law, :func:`~deepmp_edge.bench.frame_gate.conformal_rate`), the training
percentile's threshold it replaces and that threshold's refused share on these frames.

Usage: ``python -m deepmp_edge.bench.ae_gate --zoo zoo --key KEYFILE [--frames 700] [--seed S]``
(``--key``: re-sign the manifest, embed the new cards in their ``.onnx`` files and rebuild the
runtime graphs, :func:`install_cards`; without it the manifest is written unsigned). ``--dry-run``
prints the entries without writing.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from deepmp_edge.bench import stats
from deepmp_edge.bench.frame_gate import conformal_rate
from deepmp_edge.bench.task import draw_task_scene
from deepmp_edge.core.errors import Refusal
from deepmp_edge.core.frame_ood import conformal_rank
from deepmp_edge.core.tasks import WPP_ANGLES, WPP_END_HEIGHT
from deepmp_edge.io.files import write_json
from deepmp_edge.io.signing import sign_manifest
from deepmp_edge.io.zoo import load_manifest
from deepmp_edge.io.zoo_runtime import build_runtime_graphs
from deepmp_edge.planning.config import PlanningConfig
from deepmp_edge.planning.perception import DetectionError
from deepmp_edge.planning.planner import Planner, wedge_goal

__all__ = ["CALIBRATION_SEED", "QUANTILE", "STATISTIC", "wedge_pixels", "frame_statistics", "calibrated_entry", "install_cards", "main"]

#: Seed of the calibration scenes (never a benchmark's or a development seed).
CALIBRATION_SEED = 88001
#: Conformal quantile: at most 0.2 % false refusals of in-domain frames on average (needs >= 499 frames).
QUANTILE = 0.998


def wedge_pixels(perception, config: PlanningConfig) -> list[np.ndarray]:
    """Every 256x256 target pixel (2,) an exam may feed the WPP model on this frame: the seven
    wedges at the first end and at each shorter end of the wedge search (ends with no skin
    that high are left out, as the search leaves them)."""
    steps = max(1, int(config.wedge_end_retreat_steps))
    out = []
    for path in range(1, len(WPP_ANGLES) + 1):
        for end_height in WPP_END_HEIGHT + config.wedge_end_retreat * np.arange(steps + 1) / steps:
            try:
                out.append(wedge_goal(perception, path, float(end_height))[1])
            except DetectionError:
                continue
    return out


def frame_statistics(planners: dict[str, Planner], frames: int, seed: int, log=print) -> dict:
    """Score ``frames`` fresh scenes with every model.

    Parameters
    ----------
    planners : {model family: Planner}, e.g. {"cnn": Planner("cnn"), ...}

    Returns
    -------
    dict: ``scores`` {model id: array (m,) of the per-frame statistic over the frames that
    reached the models}, ``refused_upstream`` {reason class: count}, ``frames`` drawn
    """
    rng = np.random.default_rng(seed)
    any_planner = next(iter(planners.values()))
    scores: dict[str, list[float]] = {}
    upstream: dict[str, int] = {}
    t0 = time.perf_counter()
    for i in range(frames):
        _, rgb, depth = draw_task_scene(rng, "train", exam=(i % 2 == 0))
        try:
            perception = any_planner.perceive(any_planner.frame(rgb, depth))
        except Refusal as exc:
            upstream[type(exc).__name__] = upstream.get(type(exc).__name__, 0) + 1
            continue
        pixels = None
        for planner in planners.values():
            for task in ("rtp", "wpp"):
                if f"{planner.model}-{task}" not in planner.manifest["models"]:
                    continue
                mid = planner.model_id(task)
                if task == "rtp":
                    s = float(planner.run_model(perception, "rtp")["ood_score"][0])
                else:
                    pixels = wedge_pixels(perception, planner.config) if pixels is None else pixels
                    s = max((float(planner.run_model(perception, "wpp", px)["ood_score"][0]) for px in pixels),
                            default=float("nan"))
                scores.setdefault(mid, []).append(s)
        if (i + 1) % 50 == 0:
            log(f"{i + 1}/{frames} frames ({time.perf_counter() - t0:.0f} s)")
    return {"scores": {k: np.asarray(v, dtype=float) for k, v in scores.items()}, "refused_upstream": upstream,
            "frames": frames, "wall_s": round(time.perf_counter() - t0, 1)}


#: The per-frame statistic of each task, as the card records it.
STATISTIC = {"rtp": "the frame's score (one prediction per reach)",
             "wpp": "the largest score over every input an exam feeds the model on the frame: the seven wedges' "
                    "targets at the first end and at each shorter end of the wedge search"}


def calibrated_entry(old: dict, scores: np.ndarray, quantile: float, seed: int, frames: int, upstream: dict,
                     task: str = "rtp") -> dict:
    """The card's new ``ood`` entry from a model's per-frame statistics (m,) (NaN: no input)."""
    s = np.sort(scores[np.isfinite(scores)])
    k = conformal_rank(len(s), quantile)
    thr = float(s[k - 1])
    train_thr = float(old.get("train_threshold", old["threshold"]))
    refused_train = int(np.sum(s > train_thr))
    return {
        "threshold": thr,
        "calibration": {
            "method": f"split conformal, quantile {quantile}: the {k}-th smallest of {len(s)} fresh frames' statistics",
            "statistic": STATISTIC[task],
            "frames": f"bench.task.draw_task_scene, training domain, seed {seed}: {frames} drawn (exam and reach "
                      f"scenes alternately), {len(s)} reached the model",
            "refused_upstream": dict(upstream),
            "conformal_false_refusal": conformal_rate(len(s), k),
            "median_score": float(np.median(s)),
        },
        "train_threshold": train_thr,
        "percentile": old.get("percentile"),
        "train_threshold_refused": stats.proportion_ci(refused_train, len(s)),
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--zoo", type=Path, required=True)
    ap.add_argument("--frames", type=int, default=700)
    ap.add_argument("--seed", type=int, default=CALIBRATION_SEED)
    ap.add_argument("--quantile", type=float, default=QUANTILE)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--key", type=Path, default=None, help="private key to re-sign the zoo manifest with")
    ap.add_argument("--dry-run", action="store_true", help="print the entries, write nothing")
    ap.add_argument("--save", type=Path, default=None, help="also write the per-frame statistics here (.npz)")
    ap.add_argument("--scores", type=Path, default=None, help="use the statistics a run saved (--save) instead of scoring again")
    args = ap.parse_args(argv)
    manifest = load_manifest(args.zoo)  # signature checked: calibrate only a trusted zoo
    families = sorted({m.rsplit("-", 1)[0] for m in manifest["models"]})
    if args.scores is not None:  # a saved run: the statistics and how they were drawn
        with np.load(args.scores, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            res = {"scores": {k: z[k] for k in z.files if k != "meta"}, **meta}
        args.seed, args.frames = res["seed"], res["frames"]
    else:
        planners = {f: Planner(f, zoo_dir=args.zoo, threads=args.threads) for f in families}
        res = dict(frame_statistics(planners, args.frames, args.seed), seed=args.seed)
    if args.save is not None:
        meta = {k: res[k] for k in ("seed", "frames", "refused_upstream", "wall_s")}
        np.savez(args.save, meta=np.array(json.dumps(meta)), **res["scores"])
    raw = load_manifest(args.zoo, check_signature=False)
    entries = {}
    for mid, s in sorted(res["scores"].items()):
        entries[mid] = calibrated_entry(raw["models"][mid]["ood"], s, args.quantile, args.seed, args.frames,
                                        res["refused_upstream"], raw["models"][mid]["task"])
        c = entries[mid]
        print(f"{mid}: threshold {c['threshold']:.5f} (training {c['train_threshold']:.5f}, which refuses "
              f"{c['train_threshold_refused']['k']}/{c['train_threshold_refused']['n']} of these frames); expected false "
              f"refusal {c['calibration']['conformal_false_refusal']['expected']:.4f}")
    print(f"upstream refusals: {res['refused_upstream']}; wall {res['wall_s']} s")
    if args.dry_run:
        return
    for mid, e in entries.items():
        raw["models"][mid]["ood"] = e
    write_json(Path(args.zoo) / "manifest.json", raw)
    if args.key is None:
        print("the zoo manifest is unsigned now: sign it (deepmp-edge zoo sign --key ...), then embed the cards "
              "(deepmp-edge zoo embed-cards), rebuild the runtime graphs (python -m deepmp_edge.io.zoo_runtime) "
              "and sign again")
        return
    print(f"installed: {', '.join(install_cards(args.zoo, args.key))}")


def install_cards(zoo: Path, key: Path) -> list[str]:
    """Make a zoo whose manifest cards changed consistent and signed again: sign, embed each card
    in its ``.onnx`` (the file's sha256 changes), rebuild the runtime graphs derived from those
    files, sign; then rewrite the zoo README's generated model card. Needs the training extra
    (onnx). Returns the model ids."""
    from deepmp_edge.export.model_card import write_model_card
    from deepmp_edge.export.zoo_install import embed_cards  # onnx: the training extra

    sign_manifest(zoo, key)
    ids = embed_cards(zoo)
    sign_manifest(zoo, key)
    build_runtime_graphs(zoo)
    sign_manifest(zoo, key)
    write_model_card(zoo)
    return ids


if __name__ == "__main__":
    main()
