"""The documentation stands alone: a short README, links that resolve, no citation outside the repository."""

from __future__ import annotations

import re
from pathlib import Path
from urllib.parse import unquote

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = ROOT / "docs"
README_MAX_LINES = 250

LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
FENCE = re.compile(r"^(```|~~~).*?^\1[^\n]*$", re.S | re.M)
INLINE_CODE = re.compile(r"`[^`\n]*`")
HEADING = re.compile(r"^#{1,6}\s+(.+?)\s*#*\s*$", re.M)
OUTSIDE_CITATION = re.compile(r"DESIGN\.md|STYLE\.md|issue #?[0-9]", re.I)
OUTSIDE_PATH = re.compile(r"\.\./shared|/work/")
SKIP_DIRS = {"__pycache__", "node_modules", "build", "dist"}


def markdown_files() -> list[Path]:
    return [README, *sorted(DOCS.rglob("*.md"))]


def prose(text: str) -> str:
    """The text without fenced code blocks and inline code, where links are not links."""
    return INLINE_CODE.sub("", FENCE.sub("", text))


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: markup and punctuation dropped, lower case, spaces to hyphens."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link keeps its text
    text = re.sub(r"[^\w\- ]", "", text.lower())
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    for h in HEADING.findall(FENCE.sub("", path.read_text(encoding="utf-8"))):
        s = slug(h)
        n = seen.get(s, 0)
        seen[s] = n + 1
        out.add(s if n == 0 else f"{s}-{n}")
    return out


def repo_files(pattern: str) -> list[Path]:
    """Files under the repository matching ``pattern``, outside hidden folders (.git, .venv, ...)."""
    found = []
    for p in ROOT.rglob(pattern):
        parts = p.relative_to(ROOT).parts[:-1]
        if any(part.startswith(".") or part in SKIP_DIRS or part.endswith(".egg-info") for part in parts):
            continue
        found.append(p)
    return found


def test_readme_is_short():
    lines = README.read_text(encoding="utf-8").count("\n")
    assert lines <= README_MAX_LINES, f"README.md has {lines} lines, at most {README_MAX_LINES}: move detail to docs/"


def test_relative_links_resolve():
    broken = []
    cache: dict[Path, set[str]] = {}
    for md in markdown_files():
        for target in LINK.findall(prose(md.read_text(encoding="utf-8"))):
            if re.match(r"[a-z][a-z0-9+.-]*:", target, re.I):  # http:, https:, mailto:
                continue
            path_part, _, anchor = target.partition("#")
            dest = md if not path_part else (md.parent / unquote(path_part)).resolve()
            where = f"{md.relative_to(ROOT)}: {target}"
            if not dest.exists():
                broken.append(f"{where} (no such file)")
                continue
            if anchor and dest.suffix == ".md":
                if dest not in cache:
                    cache[dest] = anchors(dest)
                if anchor.lower() not in cache[dest]:
                    broken.append(f"{where} (no heading with that anchor)")
    assert not broken, "broken links:\n" + "\n".join(broken)


def test_code_and_readme_cite_nothing_outside_the_repository():
    found = []
    for path in [README, *repo_files("*.py")]:
        for n, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
            if OUTSIDE_CITATION.search(line):
                found.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()}")
    assert not found, "citations of design notes or issues:\n" + "\n".join(found)


def test_docs_cite_no_path_outside_the_repository():
    found = []
    texts = [README, *(p for p in sorted(DOCS.rglob("*")) if p.is_file() and p.suffix in (".md", ".csv", ".txt"))]
    for path in texts:
        for n, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
            if OUTSIDE_PATH.search(line) or OUTSIDE_CITATION.search(line):
                found.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()[:120]}")
    assert not found, "paths or citations outside the repository:\n" + "\n".join(found)
