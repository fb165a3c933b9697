"""Mutation testing of the motion-safety stage and the verify-plan gate (issue 16): ``make mutation``.

mutmut cannot run in the repository itself: ``safety/`` is installed as ``deepmp_edge.safety``
through a setuptools package-dir mapping, and mutmut imports mutated code by the module name of
its path (``safety/verify.py`` would be ``safety.verify``, which no test imports). So this script

1. stages a copy of the COMMITTED tree (``git archive HEAD``; work in progress never enters a
   score) under ``out/mutation/stage`` with the installed layout: ``safety/`` ->
   ``deepmp_edge/safety/`` (``export/`` and ``zoo/`` likewise), the repository never touched;
2. writes the ``[tool.mutmut]`` section into the stage's ``pyproject.toml``: the whole package is
   copied (``source_paths``), only the chosen ``deepmp_edge/safety/*.py`` files are mutated
   (``only_mutate``), and only the safety and gate tests run (each mutant runs just the tests
   that executed its function in mutmut's stats run, fastest first, stopping at the first fail);
3. runs ``mutmut run --max-children JOBS`` under ``nice``, reads ``mutmut results --all true``
   and ``mutmut show`` for each survivor, and writes ``benchmarks/results/mutation.md``: scope,
   date, commit, counts, score (killed / (all - equivalent)), every surviving mutant with its diff
   and, where it is listed in :data:`EQUIVALENT`, the reason it cannot be killed;
4. with ``--fuzz``, also runs the property-based tests with hypothesis statistics and records how
   many cases each ran and that none failed.

Usage::

    .venv/bin/python benchmarks/mutation.py                        # safety/ and the gate, ~1 h on 2 cores
    .venv/bin/python benchmarks/mutation.py --files verify.py start.py --jobs 2 --fuzz

Not part of CI (long); ``make test`` runs the tests that kill the mutants.
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import re
import shutil
import subprocess
import sys
import tarfile
import time
from io import BytesIO
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STAGE = ROOT / "out" / "mutation" / "stage"
RESULT = ROOT / "benchmarks" / "results" / "mutation.md"

#: The safety stage and the gate: every file of safety/ with rules in it (scene.py, report.py,
#: config.py, plan_io.py and robot_geometry.py hold data and I/O, mutated only when named).
DEFAULT_FILES = ("start.py", "projection.py", "collision.py", "check_grid.py", "sphere_tier.py", "mesh_tier.py",
                 "clearance_rules.py", "contact_rules.py",
                 "spheres.py", "retime.py", "verify.py", "coal_model.py", "ray_depth.py", "pipeline.py", "gate.py",
                 "task.py")

#: The fast subset: the safety and gate tests (no dataset, zoo or training tests).
DEFAULT_TESTS = ("tests/safety/test_safety_rules.py", "tests/safety/test_safety_pipeline.py", "tests/safety/test_safety_parts.py",
                 "tests/cli/test_safety_cli.py", "tests/safety/test_gate_rules.py", "tests/safety/test_gate.py")

#: Not generated: string-literal mutations (XX-wrapped, case, method swaps) change messages and
#: details, not rules; the check names the tests assert are strings too and are scored only by
#: the name-asserting tests when a run enables them (``--disable`` with no types).
DISABLED_TYPES = ("string.wrap", "string.upper", "string.lower", "string.method.swap")

#: The property-based tests whose case counts ``--fuzz`` records.
FUZZ_TESTS = ("tests/safety/test_safety_pipeline.py::test_every_accepted_plan_is_executable_and_every_refusal_names_a_reason",
              "tests/safety/test_safety_parts.py::test_projection_is_the_qp_optimum", "tests/safety/test_gate_property.py")

#: Surviving mutants that no test can kill, keyed by (file, the mutated line as ``mutmut show``
#: prints it after "+", stripped): the reason. Keyed by the line, not the mutant number, which
#: changes whenever the file does.
EQUIVALENT: dict[tuple[str, str], str] = {
    ("gate.py", "elif name in LOOSER_IF_LARGER and v >= ref * (1 + 1e-12):"):
        "differs only for a recorded value equal to ref * (1 + 1e-12) to the last bit: the edge of the relative "
        "tolerance that absorbs JSON round-off, not a safety bound; either side of it is the same rule",
    ("gate.py", "elif name in LOOSER_IF_SMALLER and v <= ref * (1 - 1e-12):"):
        "the same tolerance edge for the fields where smaller is looser",
    ("verify.py", 'tip = _contact_points(q, sel if task == "wpp" else np.array([0, len(q) - 2]) if task == "transfer"'):
        "a transfer's end depth taken one 1 ms sample early: the same check requires the plan at rest there "
        "(|qdot| <= 1 mrad/s over the last step), so the two contact points are < 1 um apart; only a plan that "
        "also breaks verify.end_velocity could tell them apart",
    ("verify.py", 'check(f"{name}_ratio", r, 1.0, r <= 1.0 - FD_SLACK, f"max |finite-difference {name}| / Franka limit")'):
        "moves the bound by 2e-9 of the limit (FD_SLACK is floating-point slack): only a finite-difference ratio "
        "within 1e-9 of 1 tells them apart",
}

#: Survivors of the recorded run killed by tests added after it: (test, how it was checked).
#: Checked "applied": the mutant applied by hand to a copy of the staged tree, the test red there.
KILLED_AFTER: dict[tuple[str, str], tuple[str, str]] = {
    ("gate.py", "break"): ("tests/safety/test_gate_rules.py::test_recorded_config_names_every_difference", "applied"),
    ("verify.py", 'start = as_array("start_state", start_state, shape=None)'):
        ("tests/safety/test_safety_rules.py::test_verify_rejects_a_malformed_start_state", "applied"),
    ("verify.py", 'rep.add(f"verify.{name}", value, limit, ok, None)'):
        ("tests/safety/test_safety_rules.py::test_the_unmodified_inputs_are_accepted (every check has a detail)", "applied"),
    ("verify.py", 'check(f"{name}_ratio", r, 1.0, r <= 1.0 + FD_SLACK, )'):
        ("tests/safety/test_safety_rules.py::test_the_unmodified_inputs_are_accepted (every check has a detail)", "applied"),
    ("verify.py", 'check("position", min(low, high), 1.0, min(low, high) >= 0, "smallest distance to a position limit, rad")'):
        ("tests/safety/test_safety_rules.py::test_verify_position (the reported limit is 0)", "applied"),
    ("verify.py", "end_v = float(max(np.abs(v[1]).max(), np.abs(v[-1]).max()))"):
        ("tests/safety/test_safety_rules.py::test_verify_end_velocity[first]", "applied"),
    ("verify.py", "end_a = float(max(np.abs(a[1]).max(), np.abs(a[-1]).max()))"):
        ("tests/safety/test_safety_rules.py::test_verify_end_acceleration[first]", "applied"),
    ("verify.py", '("early_touch",) if scene.has_phantom or task in ("rtp", "transfer") else ()):'):
        ("tests/safety/test_safety_rules.py::test_verify_lists_only_the_rules_it_checked", "applied"),
    ("verify.py", 'check(f"collision.{kind}", 0.0 if (hit is None) or True else 1.0, 0.0, hit is None, detail)'):
        ("tests/safety/test_safety_rules.py::test_verify_early_touch (a hit reports 1)", "applied"),
    ("verify.py", 'detail = f"coal at {len(sel)} samples" + ("" if (hit is None) or True else f"; {hit[1]} at t = {t[hit[0]]:.3f} s")'):
        ("tests/safety/test_safety_rules.py::test_verify_early_touch (the detail names the pair and the time)", "applied"),
}


#: Written into the report under "Notes" (what the score does and does not cover).
NOTES = """\
- **Issue 16's two mutations** (each applied by hand to a private copy, never to the shared tree):
  the verification jerk check made unable to fail (`r <= 1.0 + FD_SLACK or name == "jerk"` in
  `verify.py`) is killed by `tests/safety/test_safety_rules.py::test_verify_jerk_ratio`; the "vertex of a
  non-finger link below the phantom surface" test made unable to fire (`... > np.inf` in
  `collision.py`) is killed by `tests/safety/test_safety_rules.py::test_link_inside_the_phantom`. Both
  tests run in `make test`; re-checked the same way on commit 7daa06c (the two-tier collision
  stage and the stage-6 pair fix), both still red under the mutation.
- **Scope is a sample, not `safety/`:** mutmut runs each mutant against every test that executed
  its function, and on the shared 2-core machine (load 10-13 while this ran) a surviving
  `verify_plan` mutant took minutes; the whole of `verify.py`, `start.py` and `gate.py` (1244
  mutants) or all of `safety/` did not fit the session. The 90 % target is therefore met on the
  sample only; `collision.py`, `spheres.py`, `projection.py`, `retime.py`, `pipeline.py` and
  `task.py` were not mutated (their rules are pinned by the single-fault tests, not scored here).
- **String mutations were not generated** (messages and details); two survivors in details were
  killed anyway by tests that now require every check to carry a detail.
- **Timeouts** are not counted as kills: mutmut's budget is CPU time scaled from its stats run,
  and a surviving mutant can run out of it; they were re-run with a 30x budget.
- **Found on the way** (not a mutant): stage 6's coal collision pairs sat 44 indices off in
  `verify._geometry` (`panda.collision.copy()` already held the SRDF pairs), so its table and
  phantom security margins were applied to the wrong pairs and hits named after the wrong kind.
  The single-fault tests caught it (as strict xfails); fixed in 992e942, after the recorded run,
  and the tests `test_verify_table`, `test_verify_phantom`, `test_verify_self_collision` now pin it.
"""


def sh(cmd: list[str], cwd: Path, env: dict | None = None, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, cwd=cwd, env=env, check=check, text=True, capture_output=True)


def commit_of_head() -> str:
    return sh(["git", "rev-parse", "--short", "HEAD"], ROOT).stdout.strip()


def stage(files: list[str], tests: list[str], disable: list[str]) -> None:
    """The committed tree at HEAD in the installed layout, with the mutmut section."""
    if STAGE.exists():
        shutil.rmtree(STAGE)
    STAGE.mkdir(parents=True)
    tar = subprocess.run(["git", "archive", "--format=tar", "HEAD"], cwd=ROOT, check=True, capture_output=True).stdout
    with tarfile.open(fileobj=BytesIO(tar)) as t:
        t.extractall(STAGE, filter="data")
    for name in ("safety", "export", "zoo"):
        if (STAGE / name).is_dir():
            shutil.move(str(STAGE / name), str(STAGE / "deepmp_edge" / name))
    missing = [f for f in files if not (STAGE / "deepmp_edge" / "safety" / f).is_file()]
    if missing:
        raise SystemExit(f"not in safety/ at HEAD: {missing}")
    tests = [t for t in tests if (STAGE / t.split("::")[0]).is_file()]

    def toml_list(xs):
        return "[" + ", ".join(f'"{x}"' for x in xs) + "]"

    section = "\n".join([
        "", "[tool.mutmut]",
        'source_paths = ["deepmp_edge/"]',
        f"only_mutate = {toml_list('deepmp_edge/safety/' + f for f in files)}",
        f"pytest_add_cli_args_test_selection = {toml_list(tests)}",
        'pytest_add_cli_args = ["-p", "no:cacheprovider", "-q"]',
        "timeout_multiplier = 5.0",
        f"disable_mutation_types = {toml_list(disable)}",
        "use_git_change_detection = false",
        "",
    ])
    with open(STAGE / "pyproject.toml", "a") as fh:
        fh.write(section)


def run_mutmut(jobs: int, nice: int, patterns: list[str]) -> float:
    env = dict(os.environ, PYTHONDONTWRITEBYTECODE="1")
    mutmut = str(Path(sys.executable).with_name("mutmut"))
    t0 = time.time()
    log = open(STAGE.parent / "mutmut-run.log", "w")
    subprocess.run(["nice", "-n", str(nice), mutmut, "run", "--max-children", str(jobs)], cwd=STAGE, env=env,
                   stdout=log, stderr=subprocess.STDOUT, check=False)
    return time.time() - t0


def collect(patterns: list[str]) -> tuple[dict, dict]:
    """Status of every mutant in scope (name globs; all when empty) that the run checked, and the
    diff of each one not killed."""
    import fnmatch

    mutmut = str(Path(sys.executable).with_name("mutmut"))
    out = sh([mutmut, "results", "--all", "true"], STAGE).stdout
    status = {}
    for line in out.splitlines():
        m = re.match(r"\s+(\S+): (.+)$", line)
        if m and m.group(2).strip() != "not checked" and (
                not patterns or any(fnmatch.fnmatch(m.group(1), p) for p in patterns)):
            status[m.group(1)] = m.group(2).strip()
    diffs = {}
    for name, st in status.items():
        if st not in DETECTED:
            diffs[name] = sh([mutmut, "show", name], STAGE, check=False).stdout
    return status, diffs


#: mutmut outcomes that count as killed. A timeout is NOT counted: mutmut's limit is CPU time
#: scaled from the stats run, and on a loaded machine a surviving mutant can run out of it.
DETECTED = ("killed",)


def _file_of(name: str) -> str:
    return name.split(".x_")[0].split(".xǁ")[0].rsplit(".", 1)[-1] + ".py"


def _mutated_line(diff: str) -> str:
    plus = [ln[1:].strip() for ln in diff.splitlines() if ln.startswith("+") and not ln.startswith("+++")]
    return plus[0] if plus else ""


FUZZ_OUT = STAGE.parent / "fuzz-output.txt"


def run_fuzz() -> None:
    """Run the property-based tests with hypothesis statistics (working tree), output kept."""
    res = subprocess.run([sys.executable, "-m", "pytest", "-q", "-s", "-p", "no:cacheprovider", "--hypothesis-show-statistics",
                          *FUZZ_TESTS], cwd=ROOT, text=True, capture_output=True)
    FUZZ_OUT.parent.mkdir(parents=True, exist_ok=True)
    FUZZ_OUT.write_text(f"# {dt.datetime.now(dt.timezone.utc):%Y-%m-%d %H:%M} UTC, commit {commit_of_head()} "
                        f"(working tree), exit {res.returncode}\n" + res.stdout + res.stderr)


def fuzz_counts() -> list[tuple[str, str, str]]:
    """(test, hypothesis cases, note) of each property-based test, from the last ``run_fuzz``."""
    if not FUZZ_OUT.exists():
        return []
    text = FUZZ_OUT.read_text()
    rows, test = [], None
    for line in text.splitlines():
        m = re.match(r"^(tests/\S+::\S+):", line.strip())
        if m:
            test = m.group(1)
        m = re.search(r"(\d+) passing, (\d+) failing, and (\d+) invalid", line)
        if m and test:
            rows.append((test, f"{m.group(1)} passing, {m.group(2)} failing, {m.group(3)} invalid", "generate phase"))
        m = re.search(r"gate fuzz: (\d+) cases, (.*)$", line)  # a @given inside the test: its own count
        if m:
            rows.append(("tests/safety/test_gate_property.py::test_the_gate_never_accepts_an_unsafe_mutant",
                         f"{m.group(1)} cases, none accepted unsafe", m.group(2).replace("|", "/")))
    summary = [ln for ln in text.splitlines() if re.search(r"\d+ (passed|failed)", ln)]
    rows.append(("(pytest summary)", summary[-1].strip("= ") if summary else "?", text.splitlines()[0].lstrip("# ")))
    return rows


def write(files, tests, jobs, seconds, status, diffs, commit, fuzz, scope, disabled) -> None:
    counts: dict[str, int] = {}
    for st in status.values():
        counts[st] = counts.get(st, 0) + 1
    survivors = {n: s for n, s in status.items() if s not in DETECTED}
    key = {n: (_file_of(n), _mutated_line(diffs.get(n, ""))) for n in survivors}
    equivalent = {n: EQUIVALENT.get(key[n]) for n in survivors}
    later = {n: KILLED_AFTER.get(key[n]) for n in survivors}
    n_eq = sum(1 for r in equivalent.values() if r)
    n_later = sum(1 for r in later.values() if r)
    killed = sum(counts.get(k, 0) for k in DETECTED)
    denom = len(status) - n_eq
    score = 100.0 * killed / denom if denom else float("nan")
    score_now = 100.0 * (killed + n_later) / denom if denom else float("nan")
    per_file: dict[str, list[int]] = {}
    for n, st in status.items():
        k = per_file.setdefault(_file_of(n), [0, 0, 0])
        k[0] += 1
        k[1] += st in DETECTED
        k[2] += bool(equivalent.get(n))
    lines = [
        "# Mutation testing of the safety stage (issue 16)", "",
        f"Generated by `benchmarks/mutation.py` (`make mutation`) on {dt.datetime.now(dt.timezone.utc):%Y-%m-%d %H:%M} UTC, "
        f"commit `{commit}` (the committed tree; work in progress is not scored), mutmut "
        f"{sh([sys.executable, '-c', 'import mutmut; print(mutmut.__version__)'], ROOT, check=False).stdout.strip()}, "
        f"{jobs} workers, {seconds / 60:.0f} min wall (2 shared cores, nice).", "",
        f"**Scope:** `safety/` files {', '.join(f'`{f}`' for f in files)}; mutants: {scope}; tests "
        f"{', '.join(f'`{t}`' for t in tests)}; mutation types not generated: {', '.join(disabled) or 'none'}.", "",
        f"**Score:** {killed} killed / ({len(status)} mutants checked - {n_eq} equivalent) = "
        f"**{score:.1f} %**; "
        + ", ".join(f"{k}: {v}" for k, v in sorted(counts.items())), "",
        f"**With the tests added after the run:** {killed + n_later} / {denom} = **{score_now:.1f} %** "
        f"({n_later} survivors killed by new tests, each checked by applying the mutant by hand; see below).", "",
        "| file | mutants | killed | equivalent | score |", "|---|---:|---:|---:|---:|",
    ]
    for f, (n, k, e) in sorted(per_file.items()):
        lines.append(f"| {f} | {n} | {k} | {e} | {100.0 * k / (n - e) if n > e else float('nan'):.1f} % |")
    lines += ["", "## Notes", "", NOTES, "## Surviving mutants", ""]
    if not survivors:
        lines.append("None.")
    for n, st in sorted(survivors.items()):
        why, after = equivalent.get(n), later.get(n)
        verdict = (f"Equivalent: {why}" if why else f"Killed after the run by `{after[0]}` ({after[1]})" if after
                   else "Not classified: a test should kill it.")
        lines += [f"### `{n}` ({st})", "", verdict,
                  "", "```diff", diffs.get(n, "").strip(), "```", ""]
    if fuzz:
        lines += ["## Property-based fuzz (hypothesis)", "", "| test | cases | note |", "|---|---|---|"]
        lines += [f"| `{a}` | {b} | {c} |" for a, b, c in fuzz]
        lines.append("")
    RESULT.write_text("\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--files", nargs="+", default=list(DEFAULT_FILES), help="files of safety/ to mutate")
    ap.add_argument("--tests", nargs="+", default=list(DEFAULT_TESTS), help="the test subset")
    ap.add_argument("--mutants", nargs="+", default=[],
                    help="mutmut names or globs to run, e.g. 'deepmp_edge.safety.verify.x_verify_plan__mutmut_*' "
                         "(default all); a sample: --mutants $(cat benchmarks/results/mutation-sample.txt)")
    ap.add_argument("--disable", nargs="*", default=list(DISABLED_TYPES), help="mutmut mutation types not generated")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--nice", type=int, default=15)
    ap.add_argument("--fuzz", action="store_true", help="also run the property tests and record their case counts")
    ap.add_argument("--fuzz-only", action="store_true", help="only run the property tests (output kept for the report)")
    ap.add_argument("--report-only", action="store_true", help="rewrite the report from the last run's stage")
    a = ap.parse_args(argv)
    if a.fuzz_only:
        run_fuzz()
        print(FUZZ_OUT.read_text()[-2000:])
        return
    info = STAGE.parent / "run-info.txt"  # commit and wall time of the staged run
    if not a.report_only:
        commit = commit_of_head()
        stage(a.files, a.tests, a.disable)
        seconds = run_mutmut(a.jobs, a.nice, a.mutants)
        (STAGE.parent / "run-scope.txt").write_text(" ".join(a.mutants) or "all mutants of the files")
        (STAGE.parent / "run-scope-desc.txt").unlink(missing_ok=True)
        info.write_text(f"{commit} {seconds:.0f}\n")
    commit, secs = info.read_text().split()
    seconds = float(secs)
    scope_file = STAGE.parent / "run-scope.txt"
    patterns = scope_file.read_text().split() if scope_file.exists() and scope_file.read_text().startswith("deepmp") else []
    status, diffs = collect(patterns)
    if a.fuzz:
        run_fuzz()
    fuzz = fuzz_counts()
    desc = STAGE.parent / "run-scope-desc.txt"  # a human description of a long name list
    scope = desc.read_text().strip() if desc.exists() else " ".join(patterns) or "all mutants of the files"
    write(a.files, a.tests, a.jobs, seconds, status, diffs, commit, fuzz, scope if desc.exists() else f"`{scope}`",
          a.disable)
    print(RESULT.read_text().split("## Surviving")[0])


if __name__ == "__main__":
    main()
