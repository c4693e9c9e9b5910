"""The README and docs/ hold together: the scenario reference is what the schema generates,
every citation of a README or docs section names a heading that exists, every local link
resolves, and the README stays short."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

from cbfrrt.experiments import schema_doc

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
SCENARIOS = ROOT / "docs" / "scenarios.md"
MAX_README_LINES = 300

# A cited document: the repository's README (not assets/<x>/README.md) or a docs/ page.
_DOC = r"(?<![\w/.])(README(?:\.md)?|docs/[\w.-]+\.md)(?:'s)?"
_QUOTED = r'"[^"\n]+"'
CITATIONS = (
    # README, "Heading"   docs/foo.md, "Heading"
    re.compile(_DOC + r",\s+(" + _QUOTED + r")"),
    # README ("Heading")   README's ("Heading")   docs/foo.md ("A", "B")
    re.compile(_DOC + r"\s+\((" + _QUOTED + r"(?:,\s*" + _QUOTED + r")*)\)"),
    # README "Heading"   see README "Heading"
    re.compile(_DOC + r"\s+(" + _QUOTED + r")"),
    # (README, Heading)   (docs/foo.md, Heading)
    re.compile(r"\(" + _DOC + r",\s+([A-Z][\w-]*(?: [\w-]+)*)\)"),
)
DOC_PATH = re.compile(r"(?<![\w/.])docs/[\w.-]+\.md\b")
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
TEXT_SUFFIXES = {".py", ".toml", ".md", ".txt", ".cfg", ".ini", ".yml", ".yaml", ".sh"}


def _files() -> list[Path]:
    """Tracked and new (not ignored) text files: code, scenario files, docs, CI scripts."""
    try:
        out = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"],
                             cwd=ROOT, capture_output=True, text=True, check=True).stdout
        names = set(out.split())
    except (OSError, subprocess.CalledProcessError):  # not a git checkout (an sdist)
        skip = {".git", ".venv", "runs", "build", "dist", "artifacts", "__pycache__"}
        names = {str(p.relative_to(ROOT)) for p in ROOT.rglob("*")
                 if not skip.intersection(p.relative_to(ROOT).parts)}
    files = []
    for name in sorted(names):
        p = ROOT / name
        if p.is_file() and p != Path(__file__).resolve() and (
                p.suffix in TEXT_SUFFIXES or name.startswith(".ci/")):
            files.append(p)
    return files


def _without_fences(text: str) -> list[tuple[int, str]]:
    """(line number, line) of the Markdown text outside fenced code blocks."""
    out, fenced = [], False
    for no, line in enumerate(text.splitlines(), 1):
        if line.lstrip().startswith("```"):
            fenced = not fenced
            continue
        if not fenced:
            out.append((no, line))
    return out


def _headings(page: Path) -> list[str]:
    return [re.sub(r"^#+\s*", "", line).strip()
            for _, line in _without_fences(page.read_text(encoding="utf-8"))
            if re.match(r"#{1,6}\s", line)]


def _slug(heading: str) -> str:
    """GitHub's anchor for a heading."""
    text = heading.strip().lower().replace("`", "")
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def _anchors(page: Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    for h in _headings(page):
        s = _slug(h)
        n = seen.get(s, 0)
        out.add(s if n == 0 else f"{s}-{n}")
        seen[s] = n + 1
    return out


def _cites(heading: str, cited: str) -> bool:
    """A heading answers a citation when it is the cited text, or the cited text followed by
    a parenthesised qualifier (``Look-ahead point (`control/mobile/lookahead.py`)``)."""
    return heading == cited or heading.startswith(cited + " (")


def _target(doc: str) -> Path:
    return README if doc.startswith("README") else ROOT / doc


def _citations(text: str):
    """(document, cited heading, offset) of every section citation in ``text``."""
    found: dict[tuple[int, str], str] = {}
    for pattern in CITATIONS:
        for m in pattern.finditer(text):
            doc, what = m.group(1), m.group(2)
            names = re.findall(r'"([^"\n]+)"', what) if what.startswith('"') else [what]
            for name in names:
                found.setdefault((m.start(), name), doc)
    return [(doc, name, start) for (start, name), doc in sorted(found.items())]


def test_scenario_reference_is_generated_from_the_schema():
    text = SCENARIOS.read_text(encoding="utf-8")
    assert schema_doc.MARKER in text, (
        f"docs/scenarios.md lost its marker line; restore it and run `{schema_doc.COMMAND}`")
    assert schema_doc.render(text) == text, (
        "docs/scenarios.md differs from the schema: regenerate it with "
        f"`{schema_doc.COMMAND}` and commit it")


def test_reference_covers_every_field():
    ref = schema_doc.reference()
    models = [m for _, root, _ in schema_doc.ROOTS
              for _, m, _ in schema_doc.field_tables(root, "", False)]
    for model in models:
        for name in model.model_fields:
            assert f"| `{name}` |" in ref, f"{model.__name__}.{name} missing from the reference"


def test_readme_is_short():
    n = len(README.read_text(encoding="utf-8").splitlines())
    assert n <= MAX_README_LINES, f"README.md has {n} lines (at most {MAX_README_LINES})"


def test_the_citation_patterns_recognise_the_forms_in_use():
    text = ('(README, "Safety filter") README ("Outputs") README\'s ("Outputs") '
            'see README "Sampling" (README, Targets) docs/derivations.md\n("CBF-MPC") '
            'docs/performance.md ("OMPL baselines") (docs/performance.md, Targets) '
            'docs/design.md ("A", "B") README of assets/baxter assets/baxter/README.md')
    got = [(d, n) for d, n, _ in _citations(text)]
    assert got == [("README", "Safety filter"), ("README", "Outputs"), ("README", "Outputs"),
                   ("README", "Sampling"), ("README", "Targets"),
                   ("docs/derivations.md", "CBF-MPC"),
                   ("docs/performance.md", "OMPL baselines"),
                   ("docs/performance.md", "Targets"), ("docs/design.md", "A"),
                   ("docs/design.md", "B")]


def test_every_cited_section_exists():
    headings: dict[Path, list[str]] = {}
    broken = []
    for f in _files():
        text = f.read_text(encoding="utf-8", errors="replace")
        for doc, name, start in _citations(text):
            page = _target(doc)
            line = text.count("\n", 0, start) + 1
            where = f"{f.relative_to(ROOT)}:{line}"
            if not page.is_file():
                broken.append(f"{where}: {doc} does not exist")
                continue
            hs = headings.setdefault(page, _headings(page))
            if not any(_cites(h, name) for h in hs):
                broken.append(f"{where}: {doc} has no heading {name!r}")
    assert not broken, "citations of sections that do not exist:\n" + "\n".join(broken)


def test_every_cited_docs_page_exists():
    broken = []
    for f in _files():
        text = f.read_text(encoding="utf-8", errors="replace")
        for m in DOC_PATH.finditer(text):
            if not (ROOT / m.group(0)).is_file():
                line = text.count("\n", 0, m.start()) + 1
                broken.append(f"{f.relative_to(ROOT)}:{line}: {m.group(0)}")
    assert not broken, "references to docs pages that do not exist:\n" + "\n".join(broken)


def test_local_links_in_readme_and_docs_resolve():
    pages = [README, *sorted((ROOT / "docs").rglob("*.md"))]
    broken = []
    for page in pages:
        for no, line in _without_fences(page.read_text(encoding="utf-8")):
            for target in LINK.findall(line):
                if re.match(r"[a-z][a-z0-9+.-]*:", target):
                    continue  # http:, https:, mailto:
                path, _, anchor = target.partition("#")
                dest = (page.parent / path).resolve() if path else page
                where = f"{page.relative_to(ROOT)}:{no}: {target}"
                if not dest.exists():
                    broken.append(f"{where} (no such file)")
                elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
                    broken.append(f"{where} (no such heading)")
    assert not broken, "links that lead nowhere:\n" + "\n".join(broken)
