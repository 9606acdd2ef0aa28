"""Every repository path the docs name exists: a reader who follows README.md, docs/ or a service's README finds
the file or folder it points to (issue 6: "the docs' paths are checked to exist")."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
TOP = ("services", "schemas", "sim", "app", "bench", "deploy", "docs", "tests", "examples", ".ci")
DOCS = sorted(
    d
    for d in [
        REPO / "README.md",
        *REPO.glob("docs/*.md"),
        *REPO.glob("*/README.md"),
        *REPO.glob("services/*/README.md"),
    ]
    if not any(part.startswith(".") for part in d.relative_to(REPO).parts)  # not .pytest_cache/README.md
)
# `path`, a Markdown link target, or a bare path after a space: starting with a top-level folder of the repository
_CANDIDATE = re.compile(r"(?:`|\]\(|\s)((?:" + "|".join(re.escape(t) for t in TOP) + r")/[^\s`)\"',;:]*)")
_PLACEHOLDER = re.compile(r"[<>*{}$\[\]]|\.\.\.|…")


def _paths(doc: Path) -> list[str]:
    out = []
    for m in _CANDIDATE.finditer(doc.read_text(encoding="utf-8")):
        p = m.group(1).rstrip(".")
        if _PLACEHOLDER.search(p) or "#" in p:
            continue
        out.append(p)
    return sorted(set(out))


def _relative_to(doc: Path, path: str) -> list[Path]:
    """Where ``path`` may be meant from: the repository root, or (a service's README) its own folder."""
    return [REPO / path, doc.parent / path]


@pytest.mark.parametrize("doc", DOCS, ids=[str(d.relative_to(REPO)) for d in DOCS])
def test_every_path_a_document_names_exists(doc: Path) -> None:
    missing = [p for p in _paths(doc) if not any(c.exists() for c in _relative_to(doc, p))]
    assert missing == [], f"{doc.relative_to(REPO)} names paths that do not exist: {missing}"


_MODULE = re.compile(r"`([a-z_][a-z0-9_]*\.py)`")


@pytest.mark.parametrize("doc", [d for d in DOCS if (d.parent / "pyproject.toml").exists() and d.parent != REPO])
def test_every_module_a_distribution_readme_names_is_in_its_folder(doc: Path) -> None:
    names = sorted(set(_MODULE.findall(doc.read_text(encoding="utf-8"))))
    assert [n for n in names if not (doc.parent / n).exists()] == []


def test_the_path_check_sees_the_paths_of_the_readme() -> None:
    found = _paths(REPO / "README.md")
    assert "services/common/runtime.py" in found or any(p.startswith("services/") for p in found)
    assert len(found) >= 10
