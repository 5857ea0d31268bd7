"""The README and docs/ as a newcomer reads them: tables whose rows fit their header, links that lead somewhere,
every shipped scenario and every trajectory kind listed, and no word of the machine a page was written on."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from wmr_rt.config.controller import _TRAJECTORY_KINDS

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
README = (ROOT / "README.md").read_text(encoding="utf-8")


def prose_lines(page: Path) -> list[tuple[int, str]]:
    """The page's lines outside fenced code blocks, numbered from 1."""
    out, fenced = [], False
    for number, line in enumerate(page.read_text(encoding="utf-8").splitlines(), 1):
        if line.lstrip().startswith("```"):
            fenced = not fenced
        elif not fenced:
            out.append((number, line))
    return out


def cells(row: str) -> int:
    """The cells of a markdown table row; a `|` inside backticks is text, not a separator."""
    return len(re.sub(r"`[^`]*`", "code", row.strip()).strip("|").split("|"))


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_table_row_has_its_headers_cells(page: Path) -> None:
    bad, header = [], 0
    for number, line in prose_lines(page):
        if not line.lstrip().startswith("|"):
            header = 0
        elif header == 0:
            header = cells(line)
        elif cells(line) != header:
            bad.append(f"{page.name}:{number}: {cells(line)} cells under a header of {header}")
    assert not bad, "\n".join(bad)


def test_a_broken_row_is_caught() -> None:
    assert cells("| `phi` | float | None | None |  |") == 5  # the row docs/config.md had: "float | None" split it
    assert cells("| `a|b` | x |") == 2


LINK = re.compile(r"\]\(([^)\s]+)\)")


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces as hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_lead_to_a_file_and_heading(page: Path) -> None:
    bad = []
    for number, line in prose_lines(page):
        for target in LINK.findall(line):
            if re.match(r"[a-z]+:", target):
                continue
            path, _, anchor = target.partition("#")
            dest = (page.parent / path).resolve() if path else page
            if not dest.exists():
                bad.append(f"{page.name}:{number}: {target}: no such file")
            elif anchor and dest.is_file():
                anchors = {slug(h) for _, h in re.findall(r"^(#+) (.*)$", dest.read_text(encoding="utf-8"), re.M)}
                if anchor not in anchors:
                    bad.append(f"{page.name}:{number}: {target}: no such heading")
    assert not bad, "\n".join(bad)


def test_the_readme_lists_every_scenario_and_every_trajectory_kind() -> None:
    listed = set(re.findall(r"^- `([\w-]+)`: ", README, re.M))
    scenarios = {p.stem for p in (ROOT / "hil" / "scenarios").glob("*.toml")}
    assert len(scenarios) >= 11
    assert scenarios - listed == set(), "README: shipped scenarios not listed"
    assert set(_TRAJECTORY_KINDS) - listed == set(), "README: trajectory kinds not listed"


MACHINE = re.compile(r"/work/|\bthis session\b|\bon this (?:shared )?(?:\d-core )?(?:x86_64 )?machine\b|\bhere\)")


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_the_docs_speak_of_the_project_not_of_a_machine(page: Path) -> None:
    bad = [f"{page.name}:{n}: {line.strip()}" for n, line in prose_lines(page) if MACHINE.search(line)]
    assert not bad, "\n".join(bad)
