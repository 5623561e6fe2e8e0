"""Prints constraints.txt: the installed version of every distribution that momobs-jax and its
test extra need, directly or transitively (read from pyproject.toml and the installed
metadata), so that packages installed into the venv for other reasons are left out.

    .venv/bin/python .ci/constraints.py > constraints.txt     (or: make constraints)
"""

import importlib.metadata as md
import sys
import tomllib

from packaging.markers import Marker
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

HEADER = """\
# Exact versions tested together (Python 3.11, CPU): every direct and transitive dependency
# of momobs-jax[test]. `make` installs with `pip install -c constraints.txt -e ".[test]"`, so
# CI is reproducible; pyproject.toml holds the compatible ranges (the GPU image's jax 0.11 on
# Python 3.12 lies inside those, not inside these pins). Regenerate with `make constraints`
# after an upgrade that passes `make test`."""


def applies(marker: Marker | None, extras: frozenset[str]) -> bool:
    if marker is None:
        return True
    return any(marker.evaluate({"extra": e}) for e in (extras or {""}))


def closure(pyproject: str) -> dict[str, md.Distribution]:
    with open(pyproject, "rb") as f:
        project = tomllib.load(f)["project"]
    installed = {canonicalize_name(d.metadata["Name"]): d for d in md.distributions()}
    roots = [Requirement(r) for r in project["dependencies"]]
    roots += [Requirement(r) for r in project["optional-dependencies"]["test"]]
    seen: dict[str, frozenset[str]] = {}
    todo = [(r.name, frozenset(r.extras)) for r in roots]
    while todo:
        name, extras = todo.pop()
        key = canonicalize_name(name)
        if key in seen and extras <= seen[key]:
            continue
        seen[key] = seen.get(key, frozenset()) | extras
        if key not in installed:
            sys.exit(f"{name} is required but not installed: run `make venv` first")
        for text in installed[key].requires or []:
            req = Requirement(text)
            if applies(req.marker, seen[key]):
                todo.append((req.name, frozenset(req.extras)))
    return {key: installed[key] for key in sorted(seen)}


if __name__ == "__main__":
    print(HEADER)
    for dist in closure(sys.argv[1] if len(sys.argv) > 1 else "pyproject.toml").values():
        print(f"{dist.metadata['Name']}=={dist.version}")
