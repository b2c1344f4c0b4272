"""Every document the repository cites is in the repository (docs/design.md opens with why).

Comments, docstrings and docs cite files as `docs/design.md, "Step protocol"`: the file must be
tracked and the quoted text must be one of its headings. Documents outside the repository (the
briefing this project started from) must not be cited at all, also in archived run records
(JSON), whose protocol descriptions say "section 5.1 of the SDVT paper" as the code does."""

from __future__ import annotations

import re
import subprocess

import pytest
from conftest import REPO

TEXT_SUFFIXES = {".rs", ".py", ".md", ".proto", ".toml", ".sh", ".yaml", ".yml", ".txt", ".json"}
# Names of documents that are not part of the repository.
OUTSIDE = re.compile(
    r"ARCHITECTURE(\.md)?\b|\bspec (section )?\d|\bSDVT spec\b|reference-sdvt|style-anchors|\.\./shared/|"
    r"serving-landscape|user-requests\.md"
)
# A repository path of a document, optionally followed by a quoted heading.
CITATION = re.compile(
    r"\b((?:docs|core|trainer|server|client-py|bench|tools|proto|tests|models)/[\w./-]*[\w-]\.md)"
    r"(?:[,:]?\s*\(?\"([^\"\n]+)\")?"
)
# Comment markers that continue a citation on the next line.
CONTINUATION = re.compile(r"\n[ \t]*(?://[!/]?|#|\*|>)?[ \t]*")


def git_files() -> list[str]:
    return subprocess.run(["git", "ls-files"], cwd=REPO, capture_output=True, text=True, check=True).stdout.split()


def tracked_files() -> list[str]:
    """The text files to check."""
    return [
        path
        for path in git_files()
        if (REPO / path).suffix in TEXT_SUFFIXES
        and (REPO / path).is_file()
        and path != "tests/python/test_references.py"  # its examples are wrong on purpose
    ]


def headings(path: str) -> set[str]:
    text = (REPO / path).read_text()
    return {m.group(1).strip().strip("`") for m in re.finditer(r"^#+\s+(.+?)\s*$", text, re.MULTILINE)}


def test_no_document_outside_the_repository_is_cited():
    found = []
    for path in tracked_files():
        for number, line in enumerate((REPO / path).read_text().splitlines(), 1):
            if OUTSIDE.search(line):
                found.append(f"{path}:{number}: {line.strip()[:120]}")
    assert not found, "documents outside the repository are cited:\n" + "\n".join(found)


def citation_problems(text: str, where: str, tracked: set[str]) -> list[str]:
    problems = []
    for match in CITATION.finditer(CONTINUATION.sub(" ", text)):
        cited, heading = match.group(1), match.group(2)
        if cited not in tracked:
            problems.append(f"{where}: {cited} is not in the repository")
        elif heading and heading not in headings(cited):
            problems.append(f'{where}: {cited} has no heading "{heading}"')
    return problems


def test_every_cited_document_and_heading_exists():
    tracked = set(git_files())
    problems = []
    for path in tracked_files():
        problems += citation_problems((REPO / path).read_text(), path, tracked)
    assert not problems, "\n".join(sorted(set(problems)))


@pytest.mark.parametrize(
    "text, ok",
    [
        ('see docs/design.md, "Step protocol"', True),
        ('see docs/design.md ("Budgets").', True),
        ('see docs/design.md, "No such heading"', False),
        ("see docs/no-such-file.md", False),
        ('see docs/design.md,\n//! "Session protocol"', True),
        ('see docs/design.md,\n//! "Session protocols"', False),
    ],
)
def test_the_check_tells_good_citations_from_bad(text, ok):
    assert CITATION.search(text)
    assert (not citation_problems(text, "example", {"docs/design.md"})) == ok
