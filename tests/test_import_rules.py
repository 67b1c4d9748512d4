"""The layers run one way (DESIGN.md, "Layers run one way"): checked on every module's imports, parsed with ``ast``
(nothing is imported), lazy imports inside functions included.

- ``deepipc`` (the model library) knows no bus, simulator or device: no zenoh, ``bus``, ``nodes``, ``study``,
  ``drivers`` or ``drivers_mock``;
- the bus (``bus``) knows no model, no process, no simulator and no device: no ``deepipc``, torch, ``nodes``,
  ``study``, ``drivers`` or ``drivers_mock``;
- the pipeline's processes (``nodes``) never import the simulator or the study: the same node runs on the vehicle;
- real bridges (``drivers``) never import the simulator (``drivers_mock``), and the simulator never imports the
  real bridges: what both need (the vehicle's facts, the heading filter) has its own home; neither imports a
  pipeline process or the study;
- the emulators (``emulators``) join the simulator and a device's wire format, never the real bridges that read
  it (their bytes are made independently of the parsers they are tested against), a pipeline process or the study;
- the study (``study``) is the only layer that joins the model, the cores and the simulator; it never needs a real
  bridge;
- the homes of shared facts and code (``vehicle``, ``sensing``, ``units``, ``atomic_file``) import nothing of
  the project's other packages.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
PROJECT = ("deepipc", "bus", "nodes", "study", "drivers", "drivers_mock", "emulators", "vehicle", "sensing", "units",
           "atomic_file")
HOMES = ("vehicle", "sensing", "units", "atomic_file")


def _modules(package: str) -> list[Path]:
    return sorted((REPO / package).rglob("*.py"))


def _imports(path: Path) -> set[str]:
    """Absolute names of every module ``path`` imports (relative imports resolved from its package)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    rel = path.relative_to(REPO).with_suffix("")
    here = list(rel.parts[:-1])  # the package a relative import starts from (for __init__ too)
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here[:len(here) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            names.add(mod)
            # "from pkg import sub" may name a submodule: count it as pkg.sub too
            names.update(f"{mod}.{a.name}" for a in node.names if a.name != "*")
    return names


def _top(name: str) -> str:
    return name.split(".")[0]


def _violations(package: str, forbidden: tuple[str, ...]) -> list[str]:
    out = []
    for path in _modules(package):
        bad = sorted({n for n in _imports(path) if _top(n) in forbidden})
        if bad:
            out.append(f"{path.relative_to(REPO)} imports {', '.join(bad)}")
    return out


def test_every_package_is_parsed():
    for package in PROJECT:
        assert _modules(package), f"no modules found under {package}/"


def test_the_model_library_knows_no_bus_simulator_or_device():
    assert _violations("deepipc", ("zenoh", "bus", "nodes", "study", "drivers", "drivers_mock")) == []


def test_the_bus_knows_no_model_process_simulator_or_device():
    assert _violations("bus", ("deepipc", "torch", "nodes", "study", "drivers", "drivers_mock")) == []


def test_pipeline_processes_never_import_the_simulator_or_the_study():
    assert _violations("nodes", ("drivers_mock", "study", "drivers")) == []


def test_real_bridges_never_import_the_simulator():
    assert _violations("drivers", ("drivers_mock", "nodes", "study")) == []


def test_the_simulator_never_imports_the_real_bridges():
    assert _violations("drivers_mock", ("drivers", "nodes", "study")) == []


def test_emulators_never_import_the_real_bridges():
    assert _violations("emulators", ("drivers", "nodes", "study", "deepipc")) == []
    assert {_top(n) for n in _imports(REPO / "emulators" / "whill.py")} >= {"drivers_mock", "vehicle"}


def test_the_study_never_needs_a_real_bridge():
    assert _violations("study", ("drivers",)) == []


def test_every_python_package_is_under_a_rule():
    """A new top-level package must be given its place in the layers here before it can land."""
    found = {p.parent.name for p in REPO.glob("*/__init__.py")}
    assert found == set(PROJECT), f"packages without a rule: {sorted(found - set(PROJECT))}"


@pytest.mark.parametrize("home", HOMES)
def test_homes_of_shared_facts_import_nothing_of_the_project(home):
    others = tuple(p for p in PROJECT if p != home)
    assert _violations(home, others + ("zenoh",)) == []


def test_vehicle_units_and_atomic_file_need_only_the_standard_library():
    """Every layer imports them, the model's numpy-only control and the bus's key table included."""
    import sys

    for home in ("vehicle", "units", "atomic_file"):
        for path in _modules(home):
            extern = {_top(n) for n in _imports(path)} - {home, "__future__"}
            assert extern <= set(sys.stdlib_module_names), f"{path.relative_to(REPO)} imports {extern}"


def test_the_checker_sees_lazy_and_relative_imports():
    """The parser is what the rules stand on: an import inside a function and a relative one both count."""
    pkg = REPO / "deepipc"
    assert "vehicle.whill" in _imports(pkg / "control.py")
    names = _imports(pkg / "dataset.py")
    assert "deepipc.config" in names and "deepipc.geometry" in names  # from .config / .geometry
    names = _imports(REPO / "nodes" / "inference.py")
    assert "deepipc.control" in names  # imported inside InferenceCore.step
