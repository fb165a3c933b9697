"""One error model through the CLI: every DeepMPError subclass -> its exit code and one stderr line.

The subclasses are discovered by importing every module of the package (the export package
only where torch is installed, since it is the one place torch may be imported), so a class
added later is covered without touching this test.
"""

from __future__ import annotations

import importlib
import inspect
import pkgutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import deepmp_edge
from deepmp_edge.cli import app
from helpers import README
from deepmp_edge.core.errors import DeepMPError, InputError, Refusal

runner = CliRunner()


def _all_subclasses() -> list[type]:
    for mod in pkgutil.walk_packages(deepmp_edge.__path__, "deepmp_edge."):
        if mod.name.startswith("deepmp_edge.export") and importlib.util.find_spec("torch") is None:
            continue
        importlib.import_module(mod.name)
    seen, todo = set(), [DeepMPError]
    while todo:
        for sub in todo.pop().__subclasses__():
            if sub not in seen and sub.__module__.startswith("deepmp_edge"):
                seen.add(sub)
                todo.append(sub)
    return sorted(seen | {DeepMPError, InputError, Refusal}, key=lambda c: (c.__module__, c.__qualname__))


CLASSES = _all_subclasses()


def _instance(cls: type) -> DeepMPError:
    """An instance of ``cls`` whose message has two lines (the CLI must print one)."""
    from deepmp_edge.safety import SafetyReport

    values = {"report": SafetyReport("rtp", {}, []), "q": np.zeros(7), "path": Path("x.onnx")}
    kwargs = {}
    for name, par in list(inspect.signature(cls.__init__).parameters.items())[1:]:
        if par.kind in (par.VAR_POSITIONAL, par.VAR_KEYWORD) or par.default is not par.empty:
            continue
        ann = str(par.annotation)
        if name in values:
            kwargs[name] = values[name]
        elif "float" in ann or "int" in ann:
            kwargs[name] = 0.25
        else:
            kwargs[name] = "boom\nsecond line"
    return cls(**kwargs) if kwargs else cls("boom\nsecond line")


def test_every_class_follows_the_model():
    assert len(CLASSES) >= 15, [c.__name__ for c in CLASSES]
    for cls in CLASSES:
        assert cls.exit_code in (1, 2, 3), cls
        assert cls in (DeepMPError,) or issubclass(cls, (InputError, Refusal)), f"{cls} must subclass InputError or Refusal"


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: f"{c.__module__.split('.')[-1]}.{c.__name__}")
def test_every_error_class_maps_to_its_exit_code_and_one_line(cls, monkeypatch, tmp_path):
    exc = _instance(cls)
    from deepmp_edge.planning import planner

    def boom(*args, **kwargs):
        raise exc

    monkeypatch.setattr(planner.Planner, "__init__", boom)
    out = tmp_path / "plan.json"
    out.write_text("old")
    res = runner.invoke(app, ["plan", "img.png", "dep.npy", "--out", str(out), "--start", "0,0,0,-1,0,1,0"])
    assert res.exit_code == cls.exit_code == {InputError: 2, Refusal: 3}.get(
        next((b for b in cls.__mro__ if b in (InputError, Refusal)), None), 1), res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("refused: " if cls.exit_code == 3 else "error: ")
    assert "boom second" in lines[0] or not issubclass(cls, DeepMPError)
    assert "Traceback" not in res.output
    assert out.read_text() == "old"  # nothing replaced


def test_a_bug_exits_1_with_one_line_and_the_traceback_only_under_debug(monkeypatch, tmp_path):
    from deepmp_edge.planning import planner

    def bug(*args, **kwargs):
        raise KeyError("models")

    monkeypatch.setattr(planner.Planner, "__init__", bug)
    args = ["plan", "img.png", "dep.npy", "--out", str(tmp_path / "p.json")]
    res = runner.invoke(app, args)
    assert res.exit_code == 1
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: internal error: KeyError") and "Traceback" not in res.stderr
    res = runner.invoke(app, ["--debug", *args])
    assert res.exit_code == 1 and "Traceback" in res.stderr and "KeyError" in res.stderr.strip().splitlines()[-1]
    assert not (tmp_path / "p.json").exists()


def test_a_value_error_is_a_bug_not_bad_input(monkeypatch, tmp_path):
    from deepmp_edge.planning import planner

    def bug(*args, **kwargs):
        raise ValueError("operands could not be broadcast")

    monkeypatch.setattr(planner.Planner, "__init__", bug)
    res = runner.invoke(app, ["plan", "img.png", "dep.npy", "--out", str(tmp_path / "p.json")])
    assert res.exit_code == 1 and "internal error: ValueError" in res.stderr


@pytest.mark.parametrize("args, needle", [
    (["plan", "a.png", "b.npy", "--threads", "0"], "--threads"),
    (["plan", "a.png", "b.npy", "--threads", "x"], "--threads"),
    (["no-such-command"], "No such command"),
    (["verify-plan"], "Missing argument"),
])
def test_usage_errors_exit_2_with_one_line(args, needle):
    res = runner.invoke(app, args)
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and needle in lines[0], res.stderr


@pytest.mark.parametrize("name", ["plan", "verify-plan"])
def test_plan_and_verify_plan_help_and_readme_synopsis_match_their_options(name):
    import re

    import typer.main

    cmd = typer.main.get_command(app).commands[name]
    own = {o for p in cmd.params for o in getattr(p, "opts", []) + getattr(p, "secondary_opts", [])
           if o.startswith("--")}
    for p in cmd.params:
        if getattr(p, "help", None) is not None or p.param_type_name == "option":
            assert p.help and len(p.help) > 10, f"{name} {p.opts[0]}: no help"
    block = README.read_text().split("## The command line", 1)[1]
    block = block.split("```", 2)[1]
    mine = [c for c in block.split("deepmp-edge ")[1:] if c.startswith(name + " ")]
    assert mine, f"README synopsis lacks {name}"
    opts = set(re.findall(r"(?<![\w-])(--[a-z][a-z-]*)", " ".join(mine)))
    assert opts <= own, opts - own
    assert own - {"--help"} <= opts, f"README synopsis of {name} misses {sorted(own - {'--help'} - opts)}"
    res = runner.invoke(app, [name, "--help"], terminal_width=200)
    assert res.exit_code == 0 and f"Example: deepmp-edge {name}" in res.output


class _ClosedPipe:
    """A stdout whose reader has gone (``deepmp-edge ... | head -1`` after head exits)."""

    encoding = "utf-8"

    def write(self, s):
        raise BrokenPipeError(32, "Broken pipe")

    def flush(self):
        raise BrokenPipeError(32, "Broken pipe")

    def isatty(self):
        return False

    def fileno(self):
        import os

        return os.open(os.devnull, os.O_WRONLY)


@pytest.mark.parametrize("args", [["info"], ["verify"]])
def test_a_closed_stdout_is_not_an_internal_error(args, monkeypatch, capsys):
    """Writing to a closed pipe is the reader's choice, not a bug: no "internal error" line."""
    import sys

    monkeypatch.setattr(sys, "stdout", _ClosedPipe())
    with pytest.raises(SystemExit):
        app(args, prog_name="deepmp-edge")
    err = capsys.readouterr().err
    assert "internal error" not in err and "Traceback" not in err, err
