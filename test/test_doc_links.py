"""Every relative link in the project's Markdown reaches a file, and every ``#anchor`` a heading.

The README and docs/ link to dated blocks of RESULTS.md by their long headings; a renamed
heading breaks those links silently on GitHub, so they are checked here the way GitHub makes
anchors (lower case, punctuation dropped, spaces to hyphens, repeats numbered).
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# build outputs and tool folders (.venv, .pytest_cache, ...) are not the project's docs
SKIP_DIRS = {"runs", "build", "install", "log", "node_modules"}
LINK = re.compile(r"\]\(([^)\s]*)\)")
FENCE = re.compile(r"^\s*(```|~~~)")


def markdown_files() -> list[Path]:
    return sorted(
        p
        for p in ROOT.rglob("*.md")
        if not any(d in SKIP_DIRS or d.startswith(".") for d in p.relative_to(ROOT).parts[:-1])
    )


def slug(heading: str) -> str:
    """GitHub's anchor of a heading's text."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    seen: dict[str, int] = {}
    out: set[str] = set()
    fenced = False
    for line in path.read_text(encoding="utf-8").splitlines():
        if FENCE.match(line):
            fenced = not fenced
        if fenced or not line.startswith("#"):
            continue
        base = slug(line.lstrip("#"))
        n = seen.get(base, 0)
        seen[base] = n + 1
        out.add(base if n == 0 else f"{base}-{n}")
    return out


def links(path: Path) -> list[tuple[int, str]]:
    out = []
    fenced = False
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if FENCE.match(line):
            fenced = not fenced
        if not fenced:
            out += [(n, m.group(1)) for m in LINK.finditer(line)]
    return out


@pytest.mark.parametrize("md", markdown_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(md: Path) -> None:
    broken = []
    for n, target in links(md):
        if re.match(r"[a-z][a-z0-9+.-]*:", target):  # https:, mailto: ...: not checked offline
            continue
        file, _, anchor = target.partition("#")
        dest = (md.parent / file).resolve() if file else md
        if not dest.exists():
            broken.append(f"{md.name}:{n}: no file {file}")
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            broken.append(f"{md.name}:{n}: no heading #{anchor} in {dest.name}")
    assert not broken, "\n".join(broken)


def test_slug_follows_github() -> None:
    assert slug(" 2026-12-24 (ninth): GNSS priors at 0.7, and θt = θs") == (
        "2026-12-24-ninth-gnss-priors-at-07-and-θt--θs"
    )
