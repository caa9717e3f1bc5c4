"""The packages' import directions (issue 11, ../shared/design/architecture.md).

`contracts` (the types and conventions that cross packages) imports only the standard library and
numpy, so every package may import it. Otherwise imports go one way: mission -> bridge; bridge
imports neither mission nor sim_vehicle; sim_vehicle imports neither bridge nor mission (it is
the other end of the wire). mission may import anything (`formation run` starts sim_vehicle).

Checked twice: statically (every import statement of every module, including the lazy ones
inside functions and under TYPE_CHECKING) and by importing each package with all its modules in
a fresh interpreter.
"""
from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("contracts", "bridge", "sim_vehicle", "mission")
# package -> top-level names it must not import (contracts: see _allowed_in_contracts)
FORBIDDEN = {
    "bridge": {"mission", "sim_vehicle"},
    "sim_vehicle": {"bridge", "mission"},
    "mission": set(),
}


def _allowed_in_contracts(top: str) -> bool:
    return top in sys.stdlib_module_names or top in ("numpy", "contracts")


def _imports(source: str, module: str) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import in a module's source, wherever it stands
    (top level, a function, under TYPE_CHECKING); relative imports resolved against ``module``
    (dotted, e.g. "bridge.autopilots.px4"; a package's __init__ is "bridge.autopilots.__init__")."""
    package = module.split(".")[:-1]
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[:len(package) - node.level + 1]
                found.append((node.lineno, ".".join(base + ([node.module] if node.module else []))))
            else:
                found.append((node.lineno, node.module))
    return sorted(found)


def _violations() -> list[str]:
    bad = []
    for package in PACKAGES:
        files = sorted((REPO / package).rglob("*.py"))
        assert files, f"no modules found under {package}/"
        for path in files:
            module = ".".join(path.relative_to(REPO).with_suffix("").parts)
            for line, name in _imports(path.read_text(encoding="utf-8"), module):
                top = name.split(".")[0]
                rel = path.relative_to(REPO)
                if package == "contracts":
                    if not _allowed_in_contracts(top):
                        bad.append(f"{rel}:{line}: imports {name} (contracts: standard library and numpy only)")
                elif top in FORBIDDEN[package]:
                    bad.append(f"{rel}:{line}: imports {name} ({package} must not import {top})")
    return bad


def test_static_import_directions():
    bad = _violations()
    assert not bad, "imports against the allowed directions:\n" + "\n".join(bad)


def test_the_static_check_resolves_relative_and_sees_lazy_imports():
    src = ("from . import link\nfrom .base import X\nfrom .. import tlog\n"
           "if TYPE_CHECKING:\n    import sim_vehicle.physics\n\ndef f():\n    from mission.config import Scenario\n")
    assert _imports(src, "bridge.autopilots.px4") == [
        (1, "bridge.autopilots"), (2, "bridge.autopilots.base"), (3, "bridge"),
        (5, "sim_vehicle.physics"), (8, "mission.config")]
    assert _imports("from .frames import enu_to_ned\n", "contracts.__init__") == [(1, "contracts.frames")]


# each package with every module in it, imported alone: (package, first-party packages it must not load)
ALONE = [
    ("contracts", {"bridge", "mission", "sim_vehicle"}),
    ("sim_vehicle", {"bridge", "mission"}),
    ("bridge", {"mission", "sim_vehicle"}),
]

_PROBE = r"""
import importlib, json, pkgutil, sys
before = set(sys.modules)
package = importlib.import_module(sys.argv[1])
for info in pkgutil.walk_packages(package.__path__, package.__name__ + "."):
    if info.name.rsplit(".", 1)[-1] != "__main__":     # python -m entry points run a CLI
        importlib.import_module(info.name)
loaded = sorted(m for m in set(sys.modules) - before if "." not in m)
print(json.dumps({"file": package.__file__, "loaded": loaded}))
"""


@pytest.mark.parametrize("package, forbidden", ALONE, ids=[p for p, _ in ALONE])
def test_each_package_imports_alone(package, forbidden):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])))
    out = subprocess.run([sys.executable, "-c", _PROBE, package], cwd=REPO, env=env,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, f"importing {package} failed:\n{out.stderr}"
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert Path(result["file"]).resolve().is_relative_to(REPO), f"{package} came from {result['file']}, not {REPO}"
    loaded = set(result["loaded"])
    assert not loaded & forbidden, f"importing {package} loaded {sorted(loaded & forbidden)}"
    if package == "contracts":
        # ("_"-prefixed: private extension modules such as Cython runtimes, not a dependency)
        third_party = {m for m in loaded if not _allowed_in_contracts(m) and not m.startswith("_")}
        assert not third_party, f"importing contracts loaded {sorted(third_party)} (numpy only)"
