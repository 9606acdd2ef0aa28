"""Imports only point down: entry points -> services -> runtime -> schemas; never between two services, never up.

Each distribution folder may import the ``bridgecam.*`` packages listed for it here and nothing else of the
repository; a distribution's ``pyproject.toml`` names every third-party package it imports, so a host that installs
one service gets a working one. Read from the source with ``ast`` (nothing is imported).
"""

from __future__ import annotations

import ast
import sys
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

# folder -> (its package, the bridgecam packages it may import at module level, ... inside a function only)
LAYERS: dict[str, tuple[str, set[str], set[str]]] = {
    "schemas": ("schemas", set(), set()),
    "services/common": ("common", {"schemas"}, set()),
    "services/capture": ("capture", {"schemas", "common"}, {"sim"}),  # the `synthetic` extra, imported on use
    "services/detect": ("detect", {"schemas", "common"}, set()),
    "services/compensate": ("compensate", {"schemas", "common"}, set()),
    "services/store": ("store", {"schemas", "common"}, set()),
    "services/view": ("view", {"schemas", "common"}, set()),
    "services/notify": ("notify", {"schemas", "common"}, set()),
    "sim": ("sim", {"schemas"}, {"common"}),  # the progress bar, when the bridgecam command is installed
    "app": (
        "app",
        {"schemas", "common", "capture", "detect", "compensate", "store", "view", "notify", "sim"},
        set(),
    ),
}
# import name -> distribution name, for the third-party packages the distributions use
DIST_OF = {
    "numpy": "numpy",
    "pyarrow": "pyarrow",
    "pydantic": "pydantic",
    "cv2": "opencv-python-headless",
    "zenoh": "eclipse-zenoh",
    "scipy": "scipy",
    "numba": "numba",
    "rerun": "rerun-sdk",
    "matplotlib": "matplotlib",
}

OPTIONAL = {
    "pandas",
    "tqdm",
}  # probed inside a function, used only when present (`bridgecam query`'s table, progress bars)


def _imports(path: Path) -> list[tuple[str, bool]]:
    """``(module, at_module_level)`` for every import in ``path``."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    top_level = {id(n) for n in tree.body}
    for node in tree.body:  # imports under `if TYPE_CHECKING:` / try at module level count as module level
        if isinstance(node, ast.If | ast.Try):
            top_level |= {id(n) for n in ast.walk(node)}
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, id(node) in top_level) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append((node.module, id(node) in top_level))
    return out


def _modules(folder: str) -> list[Path]:
    return sorted((REPO / folder).glob("*.py"))


@pytest.mark.parametrize("folder", sorted(LAYERS))
def test_a_distribution_imports_only_the_layers_below_it(folder: str) -> None:
    own, allowed, lazy = LAYERS[folder]
    bad = []
    for path in _modules(folder):
        for module, top in _imports(path):
            parts = module.split(".")
            if parts[0] != "bridgecam":
                continue
            assert len(parts) >= 2 and parts[1] != "services", f"{path}: {module}"
            target = parts[1]
            if target == own or target in allowed or (not top and target in lazy):
                continue
            bad.append(f"{path.relative_to(REPO)} imports {module}")
    assert bad == []


@pytest.mark.parametrize("folder", sorted(LAYERS))
def test_a_distribution_declares_every_third_party_package_it_imports(folder: str) -> None:
    project = tomllib.loads((REPO / folder / "pyproject.toml").read_text())["project"]
    declared = {
        d.split("[")[0].split("=")[0].split(">")[0].split("<")[0].strip().lower() for d in project["dependencies"]
    }
    for extra in project.get("optional-dependencies", {}).values():
        declared |= {d.split("[")[0].split("=")[0].split(">")[0].strip().lower() for d in extra}
    missing = set()
    for path in _modules(folder):
        for module, top in _imports(path):
            root = module.split(".")[0]
            if root in sys.stdlib_module_names or root == "bridgecam" or (root in OPTIONAL and not top):
                continue
            dist = DIST_OF.get(root, root)
            if dist.lower() not in declared:
                missing.add(f"{path.relative_to(REPO)}: {module} ({dist})")
    assert sorted(missing) == []


def test_no_plain_services_or_schemas_package_and_no_namespace_init() -> None:
    """``bridgecam`` is a namespace shared by the distributions: no folder may hold ``bridgecam/__init__.py``, and
    no distribution maps a top-level ``services`` or ``schemas`` package into site-packages."""
    assert not list(REPO.glob("**/bridgecam/__init__.py"))
    for folder in LAYERS:
        tool = tomllib.loads((REPO / folder / "pyproject.toml").read_text())["tool"]["setuptools"]
        assert all(p.startswith("bridgecam.") for p in tool["packages"]), folder
        assert set(tool["package-dir"]) == set(tool["packages"])
