"""README and docs/: every relative link points at an existing file and heading; README stays short."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md")), ROOT / "deploy" / "README.md"]
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")


def _slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading."""
    s = heading.strip().lower().replace("`", "")
    s = re.sub(r"[^\w\- ]", "", s)
    return s.replace(" ", "-")


def _anchors(md: Path) -> set[str]:
    return {_slug(m.group(1)) for m in re.finditer(r"^#+\s+(.*)$", md.read_text(), re.M)}


@pytest.mark.parametrize("md", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(md: Path):
    bad = []
    for target in LINK.findall(md.read_text()):
        if re.match(r"^[a-z]+://", target) or target.startswith("mailto:"):
            continue
        path, _, anchor = target.partition("#")
        dest = (md.parent / path).resolve() if path else md
        if not dest.exists():
            bad.append(target)
        elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
            bad.append(target)
    assert not bad, f"{md.relative_to(ROOT)}: broken links {bad}"


def test_readme_is_short_and_keeps_its_sections():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 150
    for heading in ("## Quickstart", "## Data layout", "## Commands", "## Headline results (PACS)", "## Documentation"):
        assert heading in text, heading
    assert "make demo" in text and "make test" in text


def _table_rows(text: str, after: str) -> dict[str, str]:
    """The task rows (``| src→tgt | ... |``) of the first Markdown table after the line ``after``."""
    lines = text[text.index(after):].splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith("| Task |"))
    rows = {}
    for ln in lines[start + 2:]:
        if not ln.startswith("|"):
            break
        cells = [c.strip() for c in ln.strip("|").split("|")]
        if "→" in cells[0]:
            rows[cells[0]] = " | ".join(cells[1:])
    return rows


def test_headline_tables_copy_every_task_of_the_table_the_command_wrote():
    """README's and docs/results' PACS tables are the 12 rows of table-issue7/table.md, none dropped."""
    written = _table_rows((ROOT / "docs/results/table-issue7/table.md").read_text(), "## analog")
    assert len(written) == 12
    for md, after in ((ROOT / "README.md", "## Headline results (PACS)"),
                      (ROOT / "docs/results/README.md", "## The table on the one adaptation job")):
        assert _table_rows(md.read_text(), after) == written, md.name
