"""Help texts of the zoo, view, dataset and bench commands: every option explained, an example in
each command's help, and the README synopsis naming only options the commands have."""

from __future__ import annotations

import re

import click
import pytest
import typer.main
from typer.testing import CliRunner

from deepmp_edge.cli import app
from helpers import README

COMMANDS = [
    ("export",), ("verify",), ("view",),
    ("zoo", "keygen"), ("zoo", "sign"), ("zoo", "embed-cards"),
    ("dataset", "generate"), ("dataset", "check"), ("dataset", "show"),
    ("bench", "accuracy"), ("bench", "latency"),
]


def _command(path: tuple[str, ...]) -> click.Command:
    cmd = typer.main.get_command(app)
    for name in path:
        cmd = cmd.commands[name]
    return cmd


@pytest.mark.parametrize("path", COMMANDS, ids=" ".join)
def test_every_option_has_help_and_the_command_an_example(path):
    cmd = _command(path)
    for p in cmd.params:
        if isinstance(p, click.Option) and p.name != "help":
            assert p.help and len(p.help) > 10, f"{' '.join(path)} {p.opts[0]}: no help"
    res = CliRunner().invoke(app, [*path, "--help"], terminal_width=200)
    assert res.exit_code == 0
    assert f"Example: deepmp-edge {' '.join(path)}" in res.output, res.output


def test_the_readme_synopsis_names_only_existing_options():
    block = README.read_text().split("## The command line", 1)[1].split("```", 2)[1]
    chunks = [" ".join(c.split()) for c in block.split("deepmp-edge ")[1:]]  # one command each
    found = 0
    for path in COMMANDS:
        name = " ".join(path) + " "
        mine = [c for c in chunks if (c + " ").startswith(name)]
        if not mine:
            continue
        found += 1
        own = {o for p in _command(path).params for o in getattr(p, "opts", []) + getattr(p, "secondary_opts", [])}
        for opt in re.findall(r"(?<![\w-])(--[a-z][a-z-]*)", " ".join(mine)):
            assert opt in own, f"README: {' '.join(path)} has no {opt}"
    assert found >= 9
