"""The layers hold, read from the source: who may import whom, and no import circle anywhere.

firmware_protocol is the bottom; drivers and mocks stand on it and are siblings (neither imports the
other); bench is on top and imports mocks only where it starts or turns a simulator. Imports inside
functions count too: a lazy import is still a dependency.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("firmware_protocol", "drivers", "mocks", "bench", "tools")
MAY_IMPORT = {
    "firmware_protocol": {"firmware_protocol"},
    "drivers": {"firmware_protocol", "drivers"},
    "mocks": {"firmware_protocol", "mocks"},
    "bench": {"firmware_protocol", "drivers", "mocks", "bench"},
    "tools": set(PACKAGES),
}
# the only bench modules that start or turn a simulator
BENCH_MAY_IMPORT_MOCKS = {"bench.station.stages", "bench.station.ports", "bench.cli.mock_cmds"}
# bench/ itself, in packages by role (each package's docstring says the same): a package imports only these
BENCH_PACKAGES = ("common", "algorithms", "records", "procedures", "station", "reports", "integrations", "web", "cli")
BENCH_MAY_IMPORT = {
    "common": {"common"},
    "algorithms": {"algorithms"},
    "records": {"records", "algorithms", "common"},
    "procedures": {"procedures", "records", "algorithms", "common"},
    "station": {"station", "procedures", "records", "algorithms", "common"},
    "reports": {"reports", "station", "procedures", "records", "algorithms", "common"},
    "integrations": {"integrations", "reports", "station", "procedures", "records", "algorithms", "common"},
    "web": {"web", "integrations", "reports", "station", "procedures", "records", "algorithms", "common"},
    "cli": set(BENCH_PACKAGES),
}
def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> set[str]:
    module = _module_name(path)
    is_package = path.name == "__init__.py"
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".") if is_package else module.split(".")[:-1]
                base = base[: len(base) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            out.add(name)
            out.update(f"{name}.{alias.name}" for alias in node.names)
    return out


def _graph() -> dict[str, set[str]]:
    files = [p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py") if "c/" not in str(p.relative_to(ROOT))]
    modules = {_module_name(p): p for p in files}
    return {m: {d for d in _imports(p) if d in modules and d != m} for m, p in modules.items()}


def test_each_package_imports_only_the_layers_below_it() -> None:
    breaks = []
    for module, deps in _graph().items():
        top = module.split(".")[0]
        for dep in deps:
            other = dep.split(".")[0]
            if other not in MAY_IMPORT[top]:
                breaks.append(f"{module} imports {dep}")
            elif top == "bench" and other == "mocks" and module not in BENCH_MAY_IMPORT_MOCKS:
                breaks.append(f"{module} imports {dep} (bench imports mocks only to start or turn a simulator)")
    assert not breaks, breaks


def test_bench_has_only_packages_at_its_top_level() -> None:
    top = sorted(p.name for p in (ROOT / "bench").glob("*.py"))
    assert top == ["__init__.py", "__main__.py"], top
    packages = sorted(p.name for p in (ROOT / "bench").iterdir() if (p / "__init__.py").is_file())
    assert packages == sorted(BENCH_PACKAGES), packages


def test_each_bench_package_imports_only_the_packages_below_it() -> None:
    breaks = []
    for module, deps in _graph().items():
        parts = module.split(".")
        if parts[0] != "bench" or len(parts) < 2 or parts[1] not in BENCH_MAY_IMPORT:
            continue
        for dep in deps:
            dparts = dep.split(".")
            if dparts[0] == "bench" and len(dparts) > 1 and dparts[1] in BENCH_MAY_IMPORT:
                if dparts[1] not in BENCH_MAY_IMPORT[parts[1]]:
                    breaks.append(f"{module} imports {dep}")
    assert not breaks, breaks


def test_no_import_circle() -> None:
    graph = _graph()
    # a package's __init__ importing its own submodules is how packages are made, not a circle
    edges = {m: {d for d in ds if not (m.startswith(d + ".") and d in graph)} for m, ds in graph.items()}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    circles: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                circles.append(sorted(component))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    assert not circles, circles


def test_the_checker_sees_a_break() -> None:
    # the rule can fail: a drivers module that imported mocks would be named
    assert "mocks" not in MAY_IMPORT["drivers"] and "drivers" not in MAY_IMPORT["mocks"]
    assert any("firmware_protocol.clock" in d for d in _graph()["mocks.firmware"])
    # and the bench rule: the algorithms are the bottom, the CLI the top
    assert "cli" not in BENCH_MAY_IMPORT["station"] and BENCH_MAY_IMPORT["algorithms"] == {"algorithms"}
    assert any(d.startswith("bench.algorithms") for d in _graph()["bench.procedures.measure"])
