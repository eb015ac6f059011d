"""The repository's own references resolve: every docs/ anchor and file path the code, the configs and the units
cite exists, every link in the docs and the README lands on a heading, and nothing points outside the repository
(the original design brief's sections, a tracker's issue numbers)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "vvdyno_rt"
CODE_DIRS = ("vvdyno_rt", "tests", "bench", "config", "systemd", ".ci", "dbc")
CODE_SUFFIXES = {".py", ".yaml", ".service", ".sh", ".link", ".network", ".dbc", ""}
SUBPACKAGES = sorted(p.name for p in PKG.iterdir() if p.is_dir() and (p / "__init__.py").exists())
TOP = ("vvdyno_rt", "tests", "bench", "config", "dbc", "systemd", "docs", ".ci")
GONE = ("rt",)  # folders that no longer exist: a path through one is stale

# a path as the code writes it: from the repository's top (docs/loop.md, tests/twoproc.py, config/plant/x.yaml) or
# from the package (runtime/tick.py, control/linalg.py); an optional #anchor after a .md
PATH_RX = re.compile(r"(?<![\w./-])((?:%s)/[\w./-]*[\w-]\.(?:py|md|yaml|dbc|service|sh|link|network|csv|json))(#[\w-]+)?"
                     % "|".join(re.escape(t) for t in TOP + tuple(SUBPACKAGES) + GONE))
BARE_RX = re.compile(r"(?<![\w./-])(\w+\.py)\b")  # a module named by its file alone: tick.py, twoproc.py


def slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading: lower case, punctuation dropped, spaces to hyphens."""
    s = heading.strip().lower()
    s = re.sub(r"[^\w\- ]", "", s)
    return s.replace(" ", "-")


def anchors(md: Path) -> set[str]:
    out: set[str] = set()
    in_code = False
    for line in md.read_text(encoding="utf-8").splitlines():
        if line.startswith("```"):
            in_code = not in_code
        elif not in_code and line.startswith("#"):
            out.add(slug(line.lstrip("#")))
    return out


def code_files() -> list[Path]:
    files = []
    for d in CODE_DIRS:
        for p in (ROOT / d).rglob("*"):
            if p.is_file() and p.suffix in CODE_SUFFIXES and "__pycache__" not in p.parts and p.name != "test_docs.py":
                files.append(p)
    return sorted(files)


def resolve(ref: str) -> Path | None:
    for base in (ROOT, PKG):
        if (base / ref).exists():
            return base / ref
    return None


def test_every_path_and_anchor_the_code_cites_exists():
    missing = []
    for f in code_files():
        text = f.read_text(encoding="utf-8", errors="replace")
        for m in PATH_RX.finditer(text):
            ref, anchor = m.group(1), m.group(2)
            if "*" in ref or ref.startswith(("tests/harness/guest", "config/plant/*")):
                continue
            target = resolve(ref)
            line = text.count("\n", 0, m.start()) + 1
            if target is None:
                missing.append(f"{f.relative_to(ROOT)}:{line}: {ref} does not exist")
            elif anchor and target.suffix == ".md" and anchor[1:] not in anchors(target):
                missing.append(f"{f.relative_to(ROOT)}:{line}: {ref}{anchor}: no such heading in {ref}")
    assert not missing, "\n".join(missing)


def _md_files() -> list[Path]:
    return sorted((ROOT / "docs").glob("*.md")) + [ROOT / "README.md"]


@pytest.mark.parametrize("md", _md_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_every_link_in_the_docs_lands(md: Path):
    bad = []
    text = md.read_text(encoding="utf-8")
    for m in re.finditer(r"\]\(([^)\s]+)\)", text):
        link = m.group(1)
        if re.match(r"[a-z]+://", link):
            bad.append(f"{link}: the docs link only into the repository")
            continue
        path, _, anchor = link.partition("#")
        target = (md.parent / path).resolve() if path else md
        if not target.exists():
            bad.append(f"{link}: {path} does not exist")
        elif anchor and target.suffix == ".md" and anchor not in anchors(target):
            bad.append(f"{link}: no heading #{anchor} in {target.relative_to(ROOT)}")
    assert not bad, f"{md.relative_to(ROOT)}:\n" + "\n".join(bad)


def test_every_module_named_by_its_file_alone_exists():
    names = {p.name for d in ("vvdyno_rt", "tests", "bench") for p in (ROOT / d).rglob("*.py")}
    missing = []
    for f in code_files() + _md_files():
        text = f.read_text(encoding="utf-8", errors="replace")
        for m in BARE_RX.finditer(text):
            if m.group(1) not in names and m.group(1) not in ("setup.py", "conftest.py"):
                line = text.count("\n", 0, m.start()) + 1
                missing.append(f"{f.relative_to(ROOT)}:{line}: {m.group(1)}")
    assert not missing, "\n".join(missing)


def test_the_docs_name_only_files_that_exist():
    missing = []
    for md in _md_files():
        text = md.read_text(encoding="utf-8")
        for m in PATH_RX.finditer(text):
            if "*" not in m.group(1) and resolve(m.group(1)) is None:
                missing.append(f"{md.relative_to(ROOT)}: {m.group(1)}")
    assert not missing, "\n".join(missing)


OUTSIDE = re.compile(r"DESIGN §|DESIGN\.md|\bissues? \d+\b|\bCI runs? \d+|\.\./shared|/work/")


def test_nothing_points_outside_the_repository():
    found = []
    for f in code_files() + _md_files():
        for i, line in enumerate(f.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
            if OUTSIDE.search(line):
                found.append(f"{f.relative_to(ROOT)}:{i}: {line.strip()[:160]}")
    assert not found, "\n".join(found)


def test_slug_rules():
    assert slug(" Sign conventions") == "sign-conventions"
    assert slug("The suite's time") == "the-suites-time"
    assert slug("The dyno (eq. 9, 10)") == "the-dyno-eq-9-10"


DOTTED_RX = re.compile(r"(?<![\w.])vvdyno_rt(?:\.\w+)+")


def _resolves(dotted: str) -> bool:
    import importlib

    parts = dotted.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        for name in parts[i:]:
            if not hasattr(obj, name):
                return False
            obj = getattr(obj, name)
        return True
    return False


def test_every_dotted_name_the_code_and_docs_use_resolves():
    """vvdyno_rt.bus.rx.RxState in a docstring, python -m vvdyno_rt.runtime.rtsetup in a unit: each imports."""
    bad = []
    for f in code_files() + _md_files():
        text = f.read_text(encoding="utf-8", errors="replace")
        for m in DOTTED_RX.finditer(text):
            ref = m.group(0).rstrip(".")
            if ref.endswith((".py", ".md", ".yaml")) or not _resolves(ref):
                if ref.endswith(".py") and resolve(ref.replace(".", "/", ref.count(".") - 1)):
                    continue
                line = text.count("\n", 0, m.start()) + 1
                bad.append(f"{f.relative_to(ROOT)}:{line}: {ref}")
    assert not bad, "\n".join(sorted(set(bad)))
