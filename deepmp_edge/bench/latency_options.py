"""What ``bench latency`` measures and the targets it prints its numbers beside.

:class:`LatencyOptions` (repetitions, threads, which comparisons run), the issue's
:data:`TARGETS` and issue 12's :data:`TARGETS_12`, and :data:`CNN_MODELS` (the models the
torch-vs-onnxruntime target applies to). Used by :mod:`deepmp_edge.bench.latency` (the driver),
its measurement modules and :mod:`deepmp_edge.bench.latency_markdown`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

__all__ = ["TARGETS", "TARGETS_12", "CNN_MODELS", "LatencyOptions"]

#: The issue's targets, printed beside the measurements.
TARGETS = {
    "ort_vs_torch_speedup_cnn": 3.0,  # onnxruntime at least 3x faster than torch eager, batch 1, CNN models
    "warm_plan_p50_ms": 50.0,  # warm Planner.plan including safety
    "cold_plan_s": 3.0,  # cold `deepmp-edge plan` process
    "peak_rss_mb": 400.0,  # runtime peak RSS
    "warm_exam_s": 2.0,  # issue 10: the whole examination planned warm, 2 cores
}
#: Issue 12's targets (2 cores, p50), printed beside what this run measured.
TARGETS_12 = {
    "safety_rtp_ms": 10.0,
    "scene_from_depth_ms": 5.0,
    "warm_plan_rtp_ms": 30.0,
    "warm_plan_wpp_ms": 60.0,
    "warm_exam_s": 1.0,
    "cold_plan_s": 1.5,
    "peak_rss_mb": 300.0,
    "ort_vs_torch": 3.0,
    "ort_vs_floor": 1.5,
    "int8_speedup": 1.5,
    "int8_contact_mm": 2.0,
}
CNN_MODELS = ("cnn", "cnn_residual", "ddmp")


@dataclass(frozen=True)
class LatencyOptions:
    """What ``bench latency`` measures.

    Attributes
    ----------
    quick : bool
        CI mode: fewer repetitions, at most ``quick_models`` models, one cold run.
    torch : bool or None
        Compare with torch eager (None: when torch is installed).
    checkpoint_dir : path or None
        Torch checkpoints of the zoo (default ``export.zoo_build.CHECKPOINT_DIR``).
    calib_dir, held_dir : path or None
        RTP-RGBD sets the static int8 model is calibrated on (training frames) and judged on
        (held-out frames); fresh simulated frames where a folder is missing.
    option_sweep, option_runs : bool, int
        Each onnxruntime session option against the tuned session (:mod:`deepmp_edge.bench.ort_options`).
    exam_runs : int
        Timed warm examinations (the reach and the seven wedge paths, ``plan --task exam``) per thread count.
    """

    quick: bool = False
    runs: int = 200
    warmup: int = 10
    threads: tuple[int, ...] = (1, 2)
    plan_runs: int = 30
    exam_runs: int = 5
    cold_runs: int = 5
    quick_models: int = 2
    torch: bool | None = None
    int8: bool = True
    checkpoint_dir: str | None = None
    int8_static: bool = True
    calib_frames: int = 64
    held_frames: int = 100
    calib_dir: str | None = "data/rtp-rgbd"
    held_dir: str | None = "data/heldout/rtp-rgbd"
    option_sweep: bool = True
    option_runs: int = 100

    def effective(self) -> "LatencyOptions":
        """The options a ``quick`` run uses (fewer repetitions, one cold run, no static int8)."""
        if not self.quick:
            return self
        return replace(self, runs=min(self.runs, 20), warmup=min(self.warmup, 3), plan_runs=min(self.plan_runs, 3), cold_runs=1, exam_runs=min(self.exam_runs, 1),
                       int8_static=False, option_runs=min(self.option_runs, 10))
