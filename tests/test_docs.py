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


def _docs_rows(heading: str) -> dict[str, list[float]]:
    """{row name: [4 MSE, 4 ED]} of the section-4 table whose header starts with ``heading``."""
    text = (ROOT / "docs" / "facts.md").read_text()
    section = text[text.index("## 4."):text.index("## 5.")]
    rows, inside = {}, False
    for line in section.splitlines():
        if line.startswith(f"| {heading}"):
            inside = True
        elif inside and line.startswith("| ") and not line.startswith("|---"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            rows[cells[0]] = [float(c) for c in cells[1:]]
        elif inside and not line.startswith("|"):
            inside = False
    return rows


def test_paper_tables_in_code_match_the_docs():
    from deepmp_edge.core.paper import PAPER_NAMES, PAPER_TABLE1, PAPER_TABLE2, RTP_GROUPS, WPP_GROUPS

    def cells(row, groups):
        return [row["ave_mse"][g] for g in groups] + [row["ave_ed_mm"][g] for g in groups]

    table1 = _docs_rows("RTP-RGBD model")
    assert {PAPER_NAMES[m]: cells(r, RTP_GROUPS) for m, r in PAPER_TABLE1.items()} == table1
    table2 = _docs_rows("WPP9 model")
    wpp4 = {f"WPP4 {PAPER_NAMES[m]}": cells(r, WPP_GROUPS) for m, r in PAPER_TABLE2["WPP4"].items()}
    wpp9 = {PAPER_NAMES[m]: cells(r, WPP_GROUPS) for m, r in PAPER_TABLE2["WPP9"].items()}
    assert wpp9 | wpp4 == table2
