#!/usr/bin/env python3
"""Install bridgecam distributions sized to the host: a service and the repository distributions it needs.

    python deploy/install.py capture                      # a pier: bridgecam capture (folder, video, camera)
    python deploy/install.py 'capture[synthetic]'         # + the synthetic scene (brings the simulator)
    python deploy/install.py detect compensate store view # a central host, service by service
    python deploy/install.py bridgecam                    # everything (demo, run, process)
    python deploy/install.py capture --python /opt/bc/bin/python --dry-run   # print the pip command

Each folder with a ``pyproject.toml`` (``schemas/``, ``services/<name>/``, ``sim/``, ``app/``) is one
distribution. A distribution names the others it needs by name (``bridgecam-common==0.2.0``), and these are not
on a package index, so this script reads every ``pyproject.toml``, follows those names (and the extras asked
for) to their folders, and hands pip all the folders at once. ``pip install ./schemas ./services/common
./services/capture`` is what it runs for ``capture``. Standard library only: it runs before anything is installed.
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
_REQ = re.compile(r"^\s*([A-Za-z0-9][A-Za-z0-9._-]*)\s*(?:\[([^\]]*)\])?")


@dataclass(frozen=True)
class Distribution:
    name: str  # e.g. "bridgecam-capture"
    folder: Path
    dependencies: tuple[str, ...]
    extras: dict[str, tuple[str, ...]]


def _canonical(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def local_distributions(repo: Path = REPO) -> dict[str, Distribution]:
    """Every distribution of the repository, by canonical name."""
    out: dict[str, Distribution] = {}
    for pyproject in sorted(repo.glob("**/pyproject.toml")):
        if any(part.startswith(".") or part in ("build", "node_modules") for part in pyproject.relative_to(repo).parts):
            continue
        project = tomllib.loads(pyproject.read_text()).get("project")
        if not project:
            continue  # the repository's own tool settings
        extras = {k: tuple(v) for k, v in project.get("optional-dependencies", {}).items()}
        name = _canonical(project["name"])
        out[name] = Distribution(name, pyproject.parent, tuple(project.get("dependencies", [])), extras)
    return out


def parse_request(text: str) -> tuple[str, tuple[str, ...]]:
    """``'capture[synthetic]'`` -> ``('bridgecam-capture', ('synthetic',))``; a bare service name gets the prefix."""
    m = _REQ.match(text)
    if m is None:
        raise ValueError(f"not a distribution request: {text!r}")
    name = _canonical(m.group(1))
    extras = tuple(e.strip() for e in (m.group(2) or "").split(",") if e.strip())
    return name, extras


def closure(requests: list[str], dists: dict[str, Distribution]) -> dict[str, set[str]]:
    """The local distributions needed for ``requests``: name -> the extras asked of it."""
    needed: dict[str, set[str]] = {}
    todo = [parse_request(r) for r in requests]
    for name, _ in todo:
        if name not in dists and f"bridgecam-{name}" not in dists:
            known = ", ".join(sorted(n.removeprefix("bridgecam-") for n in dists))
            raise ValueError(f"{name!r} is not a distribution of this repository (known: {known})")
    while todo:
        name, extras = todo.pop()
        if name not in dists and f"bridgecam-{name}" in dists:
            name = f"bridgecam-{name}"
        if name not in dists:
            continue  # an ordinary package from the index: pip resolves it
        first = name not in needed
        have = needed.setdefault(name, set())
        new = set(extras) - have
        have |= new
        d = dists[name]
        if first:
            todo.extend(parse_request(r) for r in d.dependencies)
        for extra in sorted(new):
            if extra not in d.extras:
                raise ValueError(f"{d.name} has no extra {extra!r} (it has: {', '.join(d.extras) or 'none'})")
            todo.extend(parse_request(r) for r in d.extras[extra])
    return needed


def pip_arguments(requests: list[str], dists: dict[str, Distribution], editable: bool = False) -> list[str]:
    """The arguments after ``pip install`` that install ``requests`` from the repository's folders."""
    args: list[str] = []
    for name, extras in sorted(closure(requests, dists).items()):
        folder = str(dists[name].folder)
        target = f"{folder}[{','.join(sorted(extras))}]" if extras else folder
        if editable:
            args += ["-e", target]
        else:
            # the plain folder too: pip before 24 resolves `folder[extra]` alone, for another distribution's
            # plain requirement on it, against the index only ("No matching distribution")
            args += [folder, target] if extras else [folder]
    return args


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("services", nargs="+", help="capture, detect, compensate, store, view, sim, bridgecam, ... [extra]")
    p.add_argument("--python", default=sys.executable, help="the interpreter whose environment gets the install")
    p.add_argument("--editable", action="store_true", help="editable installs (development)")
    p.add_argument("--dry-run", action="store_true", help="print the pip command instead of running it")
    a, pip_extra = p.parse_known_args(argv)  # anything else goes to pip (e.g. --no-cache-dir)
    try:
        args = pip_arguments(a.services, local_distributions(), a.editable)
    except ValueError as e:
        print(f"install: {e}", file=sys.stderr)
        return 2
    cmd = [a.python, "-m", "pip", "install", *args, *pip_extra]
    if a.dry_run:
        print(" ".join(cmd))
        return 0
    if not a.editable:
        # setuptools builds a wheel from <folder>/build/lib, which keeps files since removed from the folder:
        # start each build clean so an install holds exactly what the folder holds
        for name in closure(a.services, local_distributions()):
            shutil.rmtree(local_distributions()[name].folder / "build", ignore_errors=True)
    return subprocess.call(cmd)


if __name__ == "__main__":
    sys.exit(main())
