"""The import layering, read from the source: shared <- services <- handover, each service alone, the
folders of handover/ in one order with no loop, and the live harness and the tools free of services/.

Every import counts, a function's local import too (it is a dependency all the same)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

pytestmark = pytest.mark.unit

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("shared", "services", "handover")

HANDOVER_ORDER = (
    "handover",
    "handover.hosts",
    "handover.tools",
    "handover.view",
    "handover.live",
    "handover.commands",
)
"""handover/'s layers, lowest first: the top-level modules (the in-process run, metrics, summaries, the
child process), the hosts, the tools (records, reports), the view, the live rig, the command line. A
folder imports only the folders before it."""

NO_SERVICES = ("handover.live.harness", "handover.tools")
"""What reads the rig from outside, as any Zenoh client could: never a service's code, even indirectly."""


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            mods[name] = path
    return mods


MODULES = _modules()


def _imports(name: str) -> set[str]:
    """The project modules that module ``name`` imports (an ``from m import x`` is ``m``, or ``m.x`` when
    that is a module)."""
    path = MODULES[name]
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package[: len(package) - node.level + 1] + ([node.module] if node.module else []))
            found.add(base)
            found.update(f"{base}.{a.name}" for a in node.names)
    return {m for m in found if m in MODULES and m != name}


GRAPH = {name: _imports(name) for name in MODULES}


def _folder(name: str) -> str:
    parts = name.split(".")
    if parts[0] != "handover":
        return parts[0]
    if len(parts) > 1 and (ROOT / "handover" / parts[1]).is_dir():
        return f"handover.{parts[1]}"
    return "handover"


def _reach(start: str) -> dict[str, list[str]]:
    """Every module reachable from ``start``, each with one import chain that reaches it."""
    chains = {start: [start]}
    todo = [start]
    while todo:
        m = todo.pop()
        for d in sorted(GRAPH[m]):
            if d not in chains:
                chains[d] = [*chains[m], d]
                todo.append(d)
    return chains


def test_the_graph_is_read_from_real_imports():
    assert "shared.messages" in GRAPH["shared.keys"] or "shared.arms" in GRAPH["shared.keys"]
    assert "services.plant.arbiter" in GRAPH["services.plant.service"]
    assert "handover.process" in GRAPH["handover.live.supervisor"]
    assert len(MODULES) > 100
    assert any(m.startswith("services.controller") for m in _reach("handover.sim"))  # the in-process run does


def test_shared_imports_nothing_of_services_or_handover():
    bad = {m: sorted(d for d in deps if _folder(d) != "shared") for m, deps in GRAPH.items() if _folder(m) == "shared"}
    assert {m: d for m, d in bad.items() if d} == {}


def test_each_service_imports_only_shared_and_itself():
    bad = {}
    for m, deps in GRAPH.items():
        if not m.startswith("services."):
            continue
        own = ".".join(m.split(".")[:2])
        wrong = sorted(d for d in deps if not (d.startswith("shared") or d.startswith(own) or d == "services"))
        if wrong:
            bad[m] = wrong
    assert bad == {}


@pytest.mark.parametrize("start", NO_SERVICES)
def test_the_harness_and_the_tools_reach_nothing_of_services(start):
    starts = [m for m in MODULES if m == start or m.startswith(f"{start}.")]
    assert starts
    reached = {}
    for s in starts:
        for m, chain in _reach(s).items():
            if m.startswith("services"):
                reached[m] = " -> ".join(chain)
    assert reached == {}


def test_handover_folders_import_only_the_layers_below():
    rank = {f: i for i, f in enumerate(HANDOVER_ORDER)}
    assert set(rank) == {_folder(m) for m in MODULES if m.startswith("handover")}
    upward = sorted(
        f"{m} -> {d}"
        for m, deps in GRAPH.items()
        if m.startswith("handover")
        for d in deps
        if d.startswith("handover") and rank[_folder(d)] > rank[_folder(m)]
    )
    assert upward == []
