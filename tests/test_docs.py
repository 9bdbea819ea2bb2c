"""The repository explains itself (docs/README.md).

Nothing in it may point to notes kept outside the repository (paper notes,
autopilot notes, issue or task texts, paths to sibling directories), and every
relative link in the README and docs/ must resolve to a file of the
repository (and to a heading, when it names one).  Code comments point into
docs/ instead.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

pytestmark = pytest.mark.unit

ROOT = Path(__file__).resolve().parents[1]
#: What is scanned for outside references: the packages, the tests, the docs, the README, the build and CI files.
SCANNED = ("gcs", "sitl_vehicle", "link", "tests", "docs", "README.md", "pyproject.toml", ".ci")
#: Markdown files whose links must resolve.
MARKDOWN = ("README.md", "docs")
SKIP_DIRS = {"__pycache__", ".pytest_cache", ".ruff_cache"}
SKIP_SUFFIXES = {".png", ".jpg", ".jpeg", ".gif", ".svg", ".pdf", ".pyc", ".tlog", ".bin"}

#: (pattern, what it is): references a reader of the repository alone cannot follow.
OUTSIDE_REFERENCES = (
    (re.compile(r"\bNOTES\b"), "the paper notes kept outside (use docs/paper-notes.md)"),
    (re.compile(r"autopilots\.md"), "the autopilot notes kept outside (use docs/wire.md)"),
    (re.compile(r"shared/"), "a shared directory outside the repository"),
    (re.compile(r"\.\./\.\./|(?<![.\w])\.\./(?!README\.md)"), "a path out of the repository"),
    (re.compile(r"/work/"), "an absolute path of the development machine"),
    (re.compile(r"\bissue\s+\d", re.IGNORECASE), "a numbered issue note"),
    (re.compile(r"\(issue\s*:", re.IGNORECASE), "an issue note"),
    (re.compile(r"\bthe\s+(?:\w+\s+)?issue(?:'s)?\b", re.IGNORECASE), "the task's issue"),
    (re.compile(r"\bthe\s+brief\b", re.IGNORECASE), "the task's brief"),
)
#: ``../`` is allowed only in docs/*.md links back to the top-level README.
LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
FENCE = re.compile(r"^\s*(```|~~~)")
INLINE_CODE = re.compile(r"`[^`\n]*`")
CODE_PATH = re.compile(r"`((?:gcs|sitl_vehicle|link|tests|docs|\.ci)/[\w./*-]*[\w*/])`")


def scanned_files() -> list[Path]:
    """Every text file under SCANNED, except this one (it names the patterns)."""
    out: list[Path] = []
    for name in SCANNED:
        path = ROOT / name
        candidates = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
        for p in candidates:
            if SKIP_DIRS & set(p.relative_to(ROOT).parts) or p.suffix.lower() in SKIP_SUFFIXES:
                continue
            if p.resolve() == Path(__file__).resolve():
                continue
            out.append(p)
    return out


def read_text(path: Path) -> str | None:
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        return None  # a binary file: nothing to read


def outside_references(text: str) -> list[tuple[int, str, str]]:
    """(line number, matched text, what it is) for every outside reference in ``text``."""
    found = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        for pattern, what in OUTSIDE_REFERENCES:
            for m in pattern.finditer(line):
                found.append((lineno, m.group(0), what))
    return found


def markdown_files() -> list[Path]:
    out: list[Path] = []
    for name in MARKDOWN:
        path = ROOT / name
        out.extend([path] if path.is_file() else sorted(path.rglob("*.md")))
    return out


def prose_lines(text: str) -> list[tuple[int, str]]:
    """(line number, line) outside fenced code blocks, with inline code removed."""
    out, fenced = [], False
    for lineno, line in enumerate(text.splitlines(), start=1):
        if FENCE.match(line):
            fenced = not fenced
            continue
        if not fenced:
            out.append((lineno, line))
    return out


def slug(heading: str) -> str:
    """The anchor GitHub gives a heading: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    return {slug(line.lstrip("#")) for _, line in prose_lines(path.read_text(encoding="utf-8"))
            if re.match(r"#{1,6}\s", line)}


def broken_links(path: Path, root: Path = ROOT) -> list[str]:
    """Every relative link of a markdown file that does not resolve to a file (and heading) under ``root``."""
    root = root.resolve()
    bad = []
    for lineno, line in prose_lines(path.read_text(encoding="utf-8")):
        for m in LINK.finditer(INLINE_CODE.sub("", line)):
            target = m.group(1)
            where = f"{path.relative_to(root)}:{lineno}: ({target})"
            if re.match(r"[a-z][a-z0-9+.-]*:", target, re.IGNORECASE):  # http:, https:, mailto:
                continue
            file_part, _, fragment = target.partition("#")
            dest = (path.parent / file_part).resolve() if file_part else path.resolve()
            try:
                dest.relative_to(root)
            except ValueError:
                bad.append(f"{where} leaves the repository")
                continue
            if not dest.exists():
                bad.append(f"{where} does not exist")
            elif fragment and dest.suffix == ".md" and fragment not in anchors(dest):
                bad.append(f"{where} names no heading of {dest.relative_to(root)}")
    return bad


def test_nothing_refers_outside_the_repository():
    found = []
    for path in scanned_files():
        text = read_text(path)
        if text is None:
            continue
        for lineno, match, what in outside_references(text):
            found.append(f"{path.relative_to(ROOT)}:{lineno}: {match!r}: {what}")
    assert not found, "references outside the repository:\n" + "\n".join(found)


def test_markdown_links_resolve():
    files = markdown_files()
    assert ROOT / "README.md" in files and ROOT / "docs" / "README.md" in files
    bad = [b for path in files for b in broken_links(path)]
    assert not bad, "broken links:\n" + "\n".join(bad)


def test_code_paths_named_in_the_docs_exist():
    """`gcs/...`, `tests/...` and the like in the README and docs/ name files that exist (globs allowed)."""
    bad = []
    for path in markdown_files():
        for lineno, line in prose_lines(path.read_text(encoding="utf-8")):
            for m in CODE_PATH.finditer(line):
                name = m.group(1)
                hits = list(ROOT.glob(name.rstrip("/"))) if "*" in name else [ROOT / name]
                if not any(h.exists() for h in hits):
                    bad.append(f"{path.relative_to(ROOT)}:{lineno}: `{name}`")
    assert not bad, "paths named in the docs that do not exist:\n" + "\n".join(bad)


def test_docs_index_lists_every_note():
    index = (ROOT / "docs" / "README.md").read_text(encoding="utf-8")
    notes = [p.name for p in sorted((ROOT / "docs").glob("*.md")) if p.name != "README.md"]
    missing = [name for name in notes if f"({name})" not in index]
    assert not missing, f"docs/README.md does not link {missing}"


def documented_layers() -> dict[str, set[str]]:
    """layer -> may import, from the table under "## Layers" in docs/architecture.md."""
    text = (ROOT / "docs" / "architecture.md").read_text(encoding="utf-8")
    section = text.split("## Layers", 1)[1].split("\n## ", 1)[0]
    layers: dict[str, set[str]] = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 3 or not cells[0].startswith("`"):
            continue
        layer = re.match(r"`([\w.]+)`", cells[0]).group(1)
        layers[layer] = set(re.findall(r"`([\w.]+)`", cells[2]))
    return layers


def enforced_layers() -> dict[str, set[str]]:
    """The ALLOWED table of the architecture test, read from its source."""
    (path,) = list((ROOT / "tests").rglob("test_architecture.py"))
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.AnnAssign) and getattr(node.target, "id", "") == "ALLOWED":
            return {k: set(v) for k, v in ast.literal_eval(node.value).items()}
    raise AssertionError(f"no ALLOWED table in {path}")


def test_architecture_doc_matches_the_enforced_layers():
    assert documented_layers() == enforced_layers()


def test_checker_sees_planted_references():
    """The checks themselves: planted outside references and broken links are found."""
    planted = "\n".join([
        "# see " + "NOTES" + " item 3",
        "thrust means climb rate (" + "autopilots" + ".md item 5)",
        "the paper, `../" + "shared/paper/`",
        "psi_dot from H^-1 (" + "issue" + " 3 note)",
        "(" + "issue" + ": many vehicles)",
        "The " + "issue" + " allows one process",
        "the " + "robustness" + " issue",
        "(the " + "brief" + ": 0.02 to 0.5 s)",
    ])
    assert sorted({lineno for lineno, _, _ in outside_references(planted)}) == list(range(1, 9))
    clean = "numba issue #6061; Notes\n-----\nan issue with the link; docs/paper-notes.md P3"
    assert outside_references(clean) == []
    assert slug("Through the three processes: the paper's mission") == "through-the-three-processes-the-papers-mission"


def test_checker_sees_a_broken_link(tmp_path: Path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "README.md").write_text("# Read me\n", encoding="utf-8")
    page = tmp_path / "docs" / "page.md"
    page.write_text("# Top\n[ok](../README.md#read-me) [self](#top) [gone](no-such-file.md)\n"
                    "[bad](../README.md#nowhere) [out](../../elsewhere.md) [web](https://example.org)\n"
                    "`[code](in-code.md)`\n"
                    "```\n[code](not-checked.md)\n```\n", encoding="utf-8")
    bad = broken_links(page, tmp_path)
    assert len(bad) == 3, bad
    assert "no-such-file.md" in bad[0] and "nowhere" in bad[1] and "leaves the repository" in bad[2]
