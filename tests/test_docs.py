"""The documents: every relative link of README.md, ARCHITECTURE.md and docs/*.md resolves, and the README is short.

A link is ``[text](target)`` or ``![alt](target)`` (an optional ``"title"`` after the target, ``<target>``
in angle brackets) or a reference definition ``[name]: target``, outside code blocks and code spans.
``http(s)://`` and ``mailto:`` targets are not checked. A target is resolved against its page's folder
and must exist; a ``#anchor`` in a Markdown target (or a bare ``#anchor``, the page itself) must be one
of its headings' GitHub slugs (or an HTML ``id``/``name``).
"""

from __future__ import annotations

import re
from pathlib import Path
from urllib.parse import unquote

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", ROOT / "ARCHITECTURE.md", *sorted((ROOT / "docs").glob("*.md"))]
README_MAX_LINES = 120

FENCE = re.compile(r"^ {0,3}(`{3,}|~{3,})")
INLINE = re.compile(r"!?\[((?:[^\[\]]|\[[^\[\]]*\])*)\]\(\s*(<[^>]*>|[^)\s]+)(?:\s+(?:\"[^\"]*\"|'[^']*'))?\s*\)")
DEFINITION = re.compile(r"^ {0,3}\[[^\]]+\]:\s*(<[^>]*>|\S+)", re.M)
HEADING = re.compile(r"^ {0,3}(#{1,6})[ \t]+(.*?)(?:[ \t]+#+)?[ \t]*$")
HTML_ANCHOR = re.compile(r"<a\s[^>]*?(?:id|name)\s*=\s*[\"']([^\"']+)[\"']", re.I)
EXTERNAL = ("http://", "https://", "mailto:")


def prose_lines(text: str) -> list[str]:
    """The page's lines with fenced code blocks blanked (line numbers kept)."""
    out, fence = [], None
    for line in text.splitlines():
        m = FENCE.match(line)
        if fence is None and m:
            fence = m.group(1)[0] * 3
            out.append("")
        elif fence is not None:
            if line.strip().startswith(fence):
                fence = None
            out.append("")
        else:
            out.append(line)
    return out


def strip_code_spans(text: str) -> str:
    return re.sub(r"(`+)(?:(?!\1).)+?\1", lambda m: " " * len(m.group(0)), text, flags=re.S)


def links(text: str) -> list[tuple[int, str]]:
    """(line number, target) of every link and image in the page's prose."""
    prose = strip_code_spans("\n".join(prose_lines(text)))
    found = [(m.start(), m.group(2)) for m in INLINE.finditer(prose)]
    found += [(m.start(), m.group(1)) for m in DEFINITION.finditer(prose)]
    return [(prose.count("\n", 0, at) + 1, target.strip("<>")) for at, target in sorted(found)]


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: its text (links and code rendered), lower case, punctuation dropped."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link or image reads as its text
    text = re.sub(r"<[^>]+>", "", text).replace("`", "")
    text = re.sub(r"[^\w\- ]", "", text.strip().lower())
    return text.replace(" ", "-")


def anchors(page: Path) -> set[str]:
    """Every anchor of a Markdown page: its headings' slugs (repeats numbered -1, -2, ...) and HTML ids."""
    text = page.read_text(encoding="utf-8")
    seen: dict[str, int] = {}
    out = set(HTML_ANCHOR.findall(text))
    for line in prose_lines(text):
        m = HEADING.match(line)
        if not m:
            continue
        base = slug(m.group(2))
        n = seen.get(base, 0)
        seen[base] = n + 1
        out.add(base if n == 0 else f"{base}-{n}")
    return out


def _shown(path: Path) -> str:
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else path.name


def broken_links(page: Path) -> list[str]:
    out = []
    for line, target in links(page.read_text(encoding="utf-8")):
        if target.startswith(EXTERNAL):
            continue
        path, _, anchor = target.partition("#")
        resolved = (page.parent / unquote(path)).resolve() if path else page
        where = f"{_shown(page)}:{line} -> {target}"
        if not resolved.exists():
            out.append(f"{where} (no such file)")
        elif anchor and resolved.suffix == ".md" and unquote(anchor).lower() not in anchors(resolved):
            out.append(f"{where} (no heading #{anchor} in {_shown(resolved)})")
    return out


@pytest.mark.parametrize("page", PAGES, ids=[str(p.relative_to(ROOT)) for p in PAGES])
def test_every_relative_link_resolves(page):
    broken = broken_links(page)
    assert not broken, "\n".join(broken)


def test_readme_is_short():
    lines = len((ROOT / "README.md").read_text(encoding="utf-8").splitlines())
    assert lines <= README_MAX_LINES, f"README.md has {lines} lines; at most {README_MAX_LINES}"


def test_the_checker_sees_what_it_should(tmp_path):
    (tmp_path / "b.md").write_text("# A `code` heading, with: punctuation\n\n## Twice\n\n## Twice\n")
    page = tmp_path / "a.md"
    page.write_text(
        "# Top\n"
        "[ok](b.md#a-code-heading-with-punctuation) [again](b.md#twice-1) [self](#top) "
        "![img](b.md \"title\")\n"
        "[gone](c.md) [bad anchor](b.md#nope) [web](https://example.com/x) [mail](mailto:a@b.c)\n"
        "`[in code](nowhere.md)`\n"
        "```\n[in a block](nowhere.md)\n# not a heading\n```\n"
        "[ref]: missing.png\n"
    )
    assert broken_links(page) == ["a.md:3 -> c.md (no such file)", "a.md:3 -> b.md#nope (no heading #nope in b.md)",
                                  "a.md:9 -> missing.png (no such file)"]


def test_slug_matches_github():
    assert slug("Training on several envs at once (experiments `select-nenvs`, `select-nenvs2`)") == \
        "training-on-several-envs-at-once-experiments-select-nenvs-select-nenvs2"
    assert slug("Choosing beta_final on the validation seeds (experiment `beta`)") == \
        "choosing-beta_final-on-the-validation-seeds-experiment-beta"
    assert slug("The fast simulator (`--sim fast`, the default)") == "the-fast-simulator---sim-fast-the-default"
