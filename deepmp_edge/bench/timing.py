"""How long things take: repeated calls (alone or alternated with an anchor), a child process's
wall time and peak RSS (``os.wait4``), and the import time of the runtime.

Nothing here asserts on time: the benchmarks print and write what these functions measure.
"""

from __future__ import annotations

import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np

__all__ = ["percentiles", "time_pair", "time_calls", "run_wait4", "cli_command", "import_time"]


def percentiles(seconds: list[float] | np.ndarray) -> dict:
    """p50, p90, p99 and mean in milliseconds of call durations given in seconds."""
    t = np.asarray(seconds, dtype=float) * 1e3
    if t.size == 0:
        return {"p50_ms": None, "p90_ms": None, "p99_ms": None, "mean_ms": None, "n": 0}
    return {"p50_ms": float(np.percentile(t, 50)), "p90_ms": float(np.percentile(t, 90)), "p99_ms": float(np.percentile(t, 99)),
            "mean_ms": float(t.mean()), "n": int(t.size)}


def time_pair(a: Callable[[], object], b: Callable[[], object], runs: int, warmup: int) -> tuple[list[float], list[float]]:
    """Durations (s) of ``a`` and ``b`` called alternately (so both see the same machine load)."""
    for _ in range(warmup):
        a()
        b()
    ta, tb = [], []
    for _ in range(runs):
        t0 = time.perf_counter()
        a()
        t1 = time.perf_counter()
        b()
        ta.append(t1 - t0)
        tb.append(time.perf_counter() - t1)
    return ta, tb


def time_calls(fn: Callable[[], object], runs: int, warmup: int) -> list[float]:
    """Durations (s) of ``runs`` calls of ``fn`` after ``warmup`` untimed calls."""
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out



#: A forked child's ru_maxrss starts at its parent's RSS (hundreds of MB once torch is loaded in
#: this process), so the command is started from a small launcher whose own child it is.
_LAUNCHER = (
    "import os, subprocess, sys\n"
    "p = subprocess.Popen(sys.argv[1:])\n"
    "_, status, ru = os.wait4(p.pid, 0)\n"
    "sys.stderr.write(f'\\n__maxrss_kb__ {ru.ru_maxrss}\\n')\n"
    "sys.exit(os.waitstatus_to_exitcode(status))\n"
)


def run_wait4(cmd: list[str], env: dict | None = None) -> dict:
    """Run ``cmd``; wall time, exit code, peak RSS in MB (the command's process alone)."""
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-c", _LAUNCHER, *cmd], stdout=out, stderr=err, env=env)
        wall = time.perf_counter() - t0
        err.seek(0)
        lines = err.read().decode(errors="replace").strip().splitlines()
    rss = [ln for ln in lines if ln.startswith("__maxrss_kb__ ")]
    peak = float(rss[-1].split()[1]) / 1024.0 if rss else float("nan")
    tail = [ln for ln in lines if not ln.startswith("__maxrss_kb__ ") and ln.strip()][-1:] or [""]
    return {"wall_s": wall, "rc": proc.returncode, "peak_rss_mb": peak, "stderr_tail": tail[0][:300]}


def cli_command() -> list[str]:
    exe = Path(sys.executable).with_name("deepmp-edge")
    return [str(exe)] if exe.is_file() else [sys.executable, "-m", "deepmp_edge.cli"]


def import_time(modules: str = "deepmp_edge.planning.planner, deepmp_edge.safety, onnxruntime") -> dict:
    """Import time of the runtime: ``python -X importtime`` cumulative per top-level module, and
    the process wall time against a bare interpreter."""
    code = f"import {modules}"
    bare = min(run_wait4([sys.executable, "-c", "pass"])["wall_s"] for _ in range(3))
    walls = [run_wait4([sys.executable, "-c", code])["wall_s"] for _ in range(3)]
    proc = subprocess.run([sys.executable, "-X", "importtime", "-c", code], capture_output=True, text=True)
    top: dict[str, float] = {}
    pat = re.compile(r"import time:\s+(\d+)\s+\|\s+(\d+)\s+\|( *)(\S+)")
    for line in proc.stderr.splitlines():
        m = pat.match(line)
        if m and len(m.group(3)) == 1:  # top-level imports (one space of indentation)
            top[m.group(4)] = int(m.group(2)) / 1e6
    wanted = {k: v for k, v in top.items() if k.split(".")[0] in {s.strip().split(".")[0] for s in modules.split(",")} or v > 0.05}
    return {
        "modules": modules,
        "process_wall_s": float(np.median(walls)),
        "bare_python_s": bare,
        "import_s": float(np.median(walls)) - bare,
        "importtime_cumulative_s": dict(sorted(wanted.items(), key=lambda kv: -kv[1])[:8]),
    }
