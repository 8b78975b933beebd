"""The code blocks of docs/**/*.md run as written; the pages stay short, their links resolve."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).parent.parent
DOCS = [
    ROOT / "README.md",
    *sorted((ROOT / "docs").glob("*.md")),
    *sorted((ROOT / "docs").glob("*/*.md")),
]


def _page_id(path: Path) -> str:
    return str(path.relative_to(ROOT))


@pytest.mark.parametrize("path", DOCS, ids=_page_id)
def test_doc_code_blocks_run(path):
    blocks = re.findall(r"```python\n(.*?)```", path.read_text(), re.S)
    namespace: dict = {}
    for block in blocks:
        exec(compile(block, str(path), "exec"), namespace)


def test_every_test_the_guarantees_page_cites_exists():
    text = (Path(__file__).parent.parent / "docs" / "guarantees.md").read_text()
    cited = set(re.findall(r"`(test_\w+)`", text))
    defined = {
        name
        for path in Path(__file__).parent.glob("test_*.py")
        for name in re.findall(r"^def (test_\w+)", path.read_text(), re.M)
    }
    assert len(cited) > 10 and not cited - defined, sorted(cited - defined)


def _units(text: str) -> list[str]:
    """Paragraphs, and each table row on its own: the span a number and its link share."""
    out = []
    for block in re.split(r"\n\s*\n", text):
        out += block.splitlines() if block.lstrip().startswith("|") else [block]
    return out


def quoted_numbers_missing_from_results(text: str, root: Path = ROOT) -> list[tuple[str, list]]:
    """``(unit, numbers)`` where a percentage (``94.1%``) is in none of the unit's linked results."""
    problems = []
    for unit in _units(text):
        links = re.findall(r"\((?:\.\./)*(results/[^)#\s]+\.md)\)", unit)
        if not links:
            continue
        linked = "".join((root / p).read_text() for p in links if (root / p).exists())
        missing = [n for n in re.findall(r"(?<![\w.])\d+\.\d%", unit) if n[:-1] not in linked]
        if missing:
            problems.append((unit[:120], missing))
    return problems


def test_the_number_checker_sees_a_wrong_number(tmp_path):
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "r.md").write_text("Overall success: **94.1%**")
    good = "DISC **94.1%** ([`r`](results/r.md))"
    assert quoted_numbers_missing_from_results(good, tmp_path) == []
    wrong = "DISC 95.0% ([`r`](results/r.md))\n\nunlinked 12.3% is not checked"
    assert quoted_numbers_missing_from_results(wrong, tmp_path) == [
        (wrong.split("\n")[0], ["95.0%"])
    ]


@pytest.mark.parametrize("path", DOCS, ids=_page_id)
def test_numbers_next_to_a_results_link_are_in_that_file(path):
    """A success rate quoted beside a link to results/*.md appears in the linked file."""
    assert quoted_numbers_missing_from_results(path.read_text()) == []


def _broken_links(path: Path) -> list[str]:
    """Relative links of a Markdown file (``[text](target)``) whose file does not exist."""
    text = re.sub(r"```.*?```", "", path.read_text(), flags=re.S)  # code is not a link
    broken = []
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if re.match(r"[a-z]+:|#|mailto:", target):
            continue  # a URL or an anchor on the same page
        if not (path.parent / target.split("#")[0]).exists():
            broken.append(target)
    return broken


MARKDOWN = [*DOCS, ROOT / "results" / "README.md"]  # DOCS holds docs/api/*.md


@pytest.mark.parametrize("path", [p for p in MARKDOWN if p.exists()], ids=_page_id)
def test_relative_links_resolve(path):
    """Every relative link of the README and the docs points to a file of the repository
    (mkdocs checks only links between pages under docs/; see mkdocs.yml)."""
    assert not _broken_links(path), _broken_links(path)


def test_the_link_checker_sees_a_broken_link(tmp_path):
    (tmp_path / "there.md").write_text("x")
    page = tmp_path / "page.md"
    page.write_text(
        "[ok](there.md#a) [url](https://x.org) [gone](missing.md)\n```\n[c](no.md)\n```"
    )
    assert _broken_links(page) == ["missing.md"]


MAX_PAGE_BYTES = 20_000
MAX_CELL_CHARS = 300
#: a reference to an issue ("issue 12's goal", "the issue's protocol", "issue #3"): state the
#: goal or protocol itself instead
ISSUE_REFERENCE = re.compile(r"(?i)\bissues? ?(#?\d+|'s)")


def _table_cells(text: str) -> list[str]:
    """Every cell of the Markdown tables of ``text`` (code blocks are not tables)."""
    text = re.sub(r"```.*?```", "", text, flags=re.S)
    return [
        cell.strip()
        for line in text.splitlines()
        if line.lstrip().startswith("|")
        for cell in re.split(r"(?<!\\)\|", line.strip().strip("|"))
    ]


def page_problems(path: Path) -> list[str]:
    """Why ``path`` breaks the docs' limits: too many bytes, a table cell too long, or a
    reference to an issue instead of the thing itself."""
    raw = path.read_bytes()
    text = raw.decode("utf-8")
    problems = []
    if len(raw) > MAX_PAGE_BYTES:
        problems.append(f"{len(raw)} bytes (at most {MAX_PAGE_BYTES}): split the page")
    for cell in _table_cells(text):
        if len(cell) > MAX_CELL_CHARS:
            problems.append(f"a {len(cell)}-character table cell: {cell[:60]}...")
    problems += [f'names an issue: "{m.group(0)}"' for m in ISSUE_REFERENCE.finditer(text)]
    return problems


PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]


@pytest.mark.parametrize("path", PAGES, ids=_page_id)
def test_pages_are_short_with_short_cells_and_no_issue_references(path):
    """No page over 20,000 bytes, no table cell over 300 characters, no "issue 12's goal"."""
    assert page_problems(path) == []


def test_the_page_checker_sees_a_long_page_a_long_cell_and_an_issue(tmp_path):
    good = tmp_path / "good.md"
    good.write_text(
        "| a | b |\n|---|---|\n| short | " + "x" * MAX_CELL_CHARS + " |\n\nThe 95% goal.\n"
    )
    assert page_problems(good) == []
    bad = tmp_path / "bad.md"
    long_cell = "y" * (MAX_CELL_CHARS + 1)
    bad.write_text(
        f"| a | b |\n|---|---|\n| {long_cell} | short |\n\n"
        "Issue 12's goal is met; the issue's protocol.\n\n" + "z" * MAX_PAGE_BYTES
    )
    problems = page_problems(bad)
    assert len(problems) == 4, problems
    assert problems[0].startswith(f"{len(bad.read_bytes())} bytes")
    assert problems[1].startswith(f"a {MAX_CELL_CHARS + 1}-character table cell")
    assert problems[2:] == ['names an issue: "Issue 12"', 'names an issue: "issue\'s"']


def test_the_readme_stays_within_8_kb():
    """The README is the front page: what DISC is, the verdict, the headline table and the
    set-up commands; detail belongs on the pages it links."""
    size = len((ROOT / "README.md").read_bytes())
    assert size <= 8 * 1024, f"README.md is {size} bytes; move detail to docs/ (limit 8,192)"
