"""The layers of ARCHITECTURE.md: labels <- trainer <- pipeline, nothing imports upward."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MAY_IMPORT = {"labels": {"labels"}, "trainer": {"labels", "trainer"}, "pipeline": {"labels", "trainer", "pipeline"}}


def imported_packages(path: Path) -> set[str]:
    """Our top-level packages a module imports, at any depth of the file (lazy imports too)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module.split(".")[0])
    return out & set(MAY_IMPORT)


def test_no_layer_imports_upward():
    wrong = []
    for layer, allowed in MAY_IMPORT.items():
        for path in sorted((ROOT / layer).rglob("*.py")):
            for package in imported_packages(path) - allowed:
                wrong.append(f"{path.relative_to(ROOT)} imports {package}")
    assert not wrong, wrong


def test_the_check_sees_a_violation(tmp_path):
    bad = tmp_path / "m.py"
    bad.write_text("def f():\n    from pipeline.infra.common import BadInput\n")
    assert imported_packages(bad) == {"pipeline"}


def test_every_document_the_source_cites_exists():
    """A path of ours (under one of the repo's folders, or a bare .md name) named in a source file exists."""
    import re

    missing = []
    for layer in (*MAY_IMPORT, "benchmarks"):
        for path in sorted((ROOT / layer).rglob("*.py")):
            for cited in re.findall(r"(?<![\w/.])((?:[\w-]+/)*[\w-]+\.(?:md|py))\b", path.read_text()):
                ours = cited.split("/")[0] in (*MAY_IMPORT, "tests", "benchmarks", "docs", "results", "reports")
                if ours or ("/" not in cited and cited.endswith(".md") and cited != "report.md"):  # an output name
                    if not (ROOT / cited).exists():
                        missing.append(f"{path.relative_to(ROOT)} cites {cited}")
    assert not missing, missing


def test_transactions_only_through_the_store():
    """``BEGIN`` appears once in the source: in ``labels/store/connection.py``'s ``transaction()``."""
    begins = [f"{path.relative_to(ROOT)}:{n}" for layer in MAY_IMPORT for path in sorted((ROOT / layer).rglob("*.py"))
              for n, line in enumerate(path.read_text().splitlines(), 1) if "BEGIN TRANSACTION" in line.upper()]
    assert len(begins) == 1 and begins[0].startswith("labels/store/connection.py"), begins


def test_no_source_cites_an_issue_number():
    """History lives in the README and results/, not in the source (upstream's own "GH issue" notes stay)."""
    import re

    cited = [f"{path.relative_to(ROOT)}:{n}" for layer in (*MAY_IMPORT, "benchmarks")
             for path in sorted((ROOT / layer).rglob("*.py"))
             for n, line in enumerate(path.read_text().splitlines(), 1)
             if re.search(r"\bissue #?\d", line, re.I) and not re.search(r"GH issue|/issues/", line)]
    assert not cited, cited

