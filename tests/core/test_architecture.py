"""The house rules of docs/architecture.md, checked on the source: no import cycles, the data flows
one way between the subpackages, no private name reached across modules, and imports inside
functions only where they are allowed (the CLI's start-up, optional extras)."""

import ast
import pathlib

import pytest

PACKAGE = pathlib.Path(__file__).parents[2] / "warp_dmpc"

# Each subpackage and the ones it may import (besides itself). The order is the data flow:
# config -> robot -> (plant, nominal dynamics) -> scenario -> controller (planner -> inner loop)
# -> episode record -> dataset / metrics / figures; jobs call the library, the CLI only wires.
ALLOWED = {
    "core": set(),
    "robots": {"core"},
    "datasets": {"core"},
    "dynamics": {"core", "robots"},
    "nets": {"core"},
    "planning": {"core", "robots", "dynamics", "nets", "datasets"},
    "control": {"core", "robots", "dynamics", "nets", "planning"},
    "sim": {"core", "robots", "dynamics", "datasets", "control"},
    "learn": {"core", "robots", "dynamics", "nets", "planning", "datasets", "sim"},
    "jobs": {"core", "robots", "dynamics", "nets", "planning", "control", "sim", "learn", "datasets"},
    "cli": {"core", "robots", "dynamics", "nets", "planning", "control", "sim", "learn", "datasets", "jobs"},
}
# Function-level imports allowed, by module: (imported module prefix, why).
INNER_IMPORTS_ALLOWED = {
    "warp_dmpc.jobs.generate": {"ray"},  # the optional `ray` extra
    "warp_dmpc.jobs.evaluate": {"ray"},
    "warp_dmpc.jobs.video": {"mujoco", "imageio_ffmpeg"},  # MUJOCO_GL first; the optional `video` extra
    "warp_dmpc.datasets.store": {"zarr.storage", "warp_dmpc.datasets.transitions", "aiohttp"},  # fsspec, torch, aiohttp
    # only on use (an http(s) URL's timeouts)
}


def modules():
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE.parent).with_suffix("")
        name = ".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)
        yield name, path, ast.parse(path.read_text())


def imported(name: str, path: pathlib.Path, node) -> list[str]:
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    assert node.level == 0, f"{path}:{node.lineno}: relative import (the house uses absolute ones)"
    base = node.module or ""
    return [f"{base}.{a.name}" if f"{base}.{a.name}".replace(".", "/") in SOURCES else base for a in node.names]


SOURCES = {str(p.relative_to(PACKAGE.parent).with_suffix("")).removesuffix("/__init__") for p in PACKAGE.rglob("*.py")}


def graph():
    edges = {}
    for name, path, tree in modules():
        targets = set()
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                targets.update(t for t in imported(name, path, node) if t.startswith("warp_dmpc.") and t != name)
        edges[name] = targets
    return edges


def test_no_import_cycles():
    edges = graph()
    # a package's __init__ importing its own modules is not a cycle of the code
    edges = {m: {t for t in ts if not (m.count(".") == 1 and t.startswith(m + "."))} for m, ts in edges.items()}
    state, stack = {}, []

    def visit(m):
        state[m] = "open"
        stack.append(m)
        for t in sorted(edges.get(m, ())):
            if state.get(t) == "open":
                pytest.fail("import cycle: " + " -> ".join(stack[stack.index(t):] + [t]))
            if t not in state:
                visit(t)
        stack.pop()
        state[m] = "done"

    for m in sorted(edges):
        if m not in state:
            visit(m)


def test_data_flows_one_way_between_subpackages():
    bad = []
    for module, targets in graph().items():
        parts = module.split(".")
        if len(parts) < 3:
            continue
        sub = parts[1]
        for t in targets:
            other = t.split(".")[1]
            if other != sub and other not in ALLOWED[sub]:
                bad.append(f"{module} imports {t}")
    assert not bad, "\n".join(bad)
    # the two that must never meet outside the episode loop
    assert not any(t.startswith("warp_dmpc.control") for t in graph()["warp_dmpc.sim.plant"])
    assert not any(t.startswith("warp_dmpc.sim") for m, ts in graph().items() if m.startswith("warp_dmpc.control")
                   for t in ts)


def test_no_private_names_across_modules():
    """Neither imported (`from m import _x`) nor reached through a module (`m._x`)."""
    bad = []
    for name, path, tree in modules():
        module_aliases = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("warp_dmpc"):
                bad += [f"{path}:{node.lineno}: {a.name}" for a in node.names
                        if a.name.startswith("_") and not a.name.startswith("__")]
                module_aliases |= {a.asname or a.name for a in node.names
                                   if f"{node.module}.{a.name}".replace(".", "/") in SOURCES}
            if isinstance(node, ast.Import):
                module_aliases |= {a.asname or a.name.split(".")[0] for a in node.names if a.name.startswith("warp_dmpc")}
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__")
                    and isinstance(node.value, ast.Name) and node.value.id in module_aliases):
                bad.append(f"{path}:{node.lineno}: {node.value.id}.{node.attr}")
    assert not bad, "\n".join(bad)


def test_imports_inside_functions_only_where_allowed():
    bad = []
    for name, path, tree in modules():
        if name.startswith("warp_dmpc.cli"):
            continue  # the CLI imports the library per command: `dmpc --help` must not load torch and Warp
        allowed = INNER_IMPORTS_ALLOWED.get(name, set())
        for fn in ast.walk(tree):
            if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                for node in ast.walk(fn):
                    if isinstance(node, (ast.Import, ast.ImportFrom)):
                        mod = node.module if isinstance(node, ast.ImportFrom) else node.names[0].name
                        if not any(mod == a or mod.startswith(a + ".") for a in allowed):
                            bad.append(f"{path}:{node.lineno}: {mod}")
    assert not bad, "\n".join(bad)


def test_the_check_finds_a_cycle(tmp_path, monkeypatch):
    """The cycle check itself fails on a cycle (it is not a test that cannot fail)."""
    pkg = tmp_path / "warp_dmpc"
    (pkg / "core").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "core" / "__init__.py").write_text("")
    (pkg / "core" / "a.py").write_text("from warp_dmpc.core.b import x\n")
    (pkg / "core" / "b.py").write_text("from warp_dmpc.core.a import y\n")
    monkeypatch.setattr(__import__(__name__), "PACKAGE", pkg)
    monkeypatch.setattr(__import__(__name__), "SOURCES",
                        {str(p.relative_to(tmp_path).with_suffix("")).removesuffix("/__init__") for p in pkg.rglob("*.py")})
    with pytest.raises(pytest.fail.Exception, match="import cycle"):
        test_no_import_cycles()
