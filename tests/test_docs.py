"""Every reference the code makes to the facts file names the copy in this repository, and a real section."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CITE = re.compile(r"(\S*)facts\.md`*\s+section\s+(\d+)")


def _sources() -> list[Path]:
    names = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
                           cwd=ROOT, capture_output=True, check=True).stdout.decode().split("\0")
    return [ROOT / n for n in names if n.endswith((".py", ".md")) and not n.startswith(("benchmarks/results/", "docs/"))
            and (ROOT / n).is_file()]


def test_facts_citations_name_docs_facts_and_an_existing_section():
    sections = set(re.findall(r"^## (\d+)\.", (ROOT / "docs" / "facts.md").read_text(), flags=re.M))
    assert {"1", "2", "3", "4", "5"} <= sections
    bad, seen = [], 0
    for path in _sources():
        for n, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
            for prefix, section in CITE.findall(line):
                seen += 1
                if not prefix.strip("`(").endswith("docs/") or section not in sections:
                    bad.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()}")
    assert seen >= 10, seen  # the code does cite the facts
    assert not bad, "cite 'docs/facts.md section N' (N an existing section):\n" + "\n".join(bad)
