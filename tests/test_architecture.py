"""The layer order of docs/architecture.md, checked on fgnss's own imports (module level and
inside functions, TYPE_CHECKING included): no module imports from a higher layer, and the
module import graph has no cycles."""

from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parent.parent / "fgnss"

# top to bottom; a module may import from its own layer or below
LAYERS: list[tuple[str, ...]] = [
    ("fgnss.cli",),
    ("fgnss.api", "fgnss.live", "fgnss.datasets", "fgnss.sweep"),
    ("fgnss.pipeline",),
    ("fgnss.outputs", "fgnss.drive_outputs", "fgnss.inputs"),
    ("fgnss.methods",),
    ("fgnss.sources", "fgnss.stages", "fgnss.eval", "fgnss.sim"),
    ("fgnss.gating", "fgnss.graph"),
    ("fgnss.io",),
    ("fgnss.lidar", "fgnss.gnss"),
    (
        "fgnss.config",
        "fgnss.config_docs",
        "fgnss.config_lidar",
        "fgnss.config_types",
        "fgnss.errors",
        "fgnss.status",
    ),
]


def layer_of(module: str) -> int:
    best, depth = -1, -1
    for i, prefixes in enumerate(LAYERS):
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and len(p) > depth:
                best, depth = i, len(p)
    return best


def modules() -> dict[str, Path]:
    out = {}
    for f in PKG.rglob("*.py"):
        rel = f.relative_to(PKG.parent).with_suffix("")
        name = ".".join(rel.parts)
        out[name.removesuffix(".__init__")] = f
    return out


def imports_of(path: Path, name: str) -> set[str]:
    tree = ast.parse(path.read_text())
    found: set[str] = set()
    pkg = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("fgnss")}
        elif isinstance(node, ast.ImportFrom):
            mod = node.module or ""
            if node.level:
                base = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                mod = ".".join([*base, mod]) if mod else ".".join(base)
            if mod.startswith("fgnss"):
                found.add(mod)
                found |= {f"{mod}.{a.name}" for a in node.names}
    return found


def test_every_module_has_a_layer() -> None:
    missing = [m for m in modules() if m != "fgnss" and layer_of(m) < 0]
    assert not missing, missing


def test_no_upward_imports_and_no_cycles() -> None:
    mods = modules()
    graph: dict[str, set[str]] = {}
    upward = []
    for name, path in mods.items():
        deps = {d for d in imports_of(path, name) if d in mods and d != name}
        graph[name] = deps
        if name == "fgnss":
            continue
        for d in deps:
            if d != "fgnss" and layer_of(d) < layer_of(name):
                upward.append(f"{name} (layer {layer_of(name)}) imports {d} (layer {layer_of(d)})")
    assert not upward, "\n".join(sorted(upward))
    # no cycles (Tarjan would name them; a DFS with a stack is enough here)
    state: dict[str, int] = {}

    def visit(n: str, stack: list[str]) -> None:
        state[n] = 1
        for d in sorted(graph.get(n, ())):
            if state.get(d) == 1:
                raise AssertionError("import cycle: " + " -> ".join([*stack, n, d]))
            if state.get(d) is None:
                visit(d, [*stack, n])
        state[n] = 2

    for n in sorted(graph):
        if state.get(n) is None:
            visit(n, [])


# table-driven decoders: bit layouts of the navigation messages, UBX message formats
DECODERS = {"fgnss.gnss.navmsg", "fgnss.io.ubx"}


def test_module_sizes() -> None:
    """pipeline.py reads like a table of contents; no module grows past ~500 lines except
    the table-driven decoders."""
    sizes = {m: len(p.read_text().splitlines()) for m, p in modules().items()}
    assert sizes["fgnss.pipeline"] <= 300, sizes["fgnss.pipeline"]
    big = {m: n for m, n in sizes.items() if n > 510 and m not in DECODERS}
    assert not big, big


def test_every_public_name_resolves() -> None:
    """`fgnss.<name>` for every name in `fgnss.__all__` (the lazy exports point at modules
    that moved before)."""
    import fgnss

    for name in fgnss.__all__:
        assert getattr(fgnss, name) is not None, name


def test_tab_completion_lists_the_public_names() -> None:
    """`dir(fgnss)` (what IPython/Jupyter complete from) holds every lazy public name."""
    import rlcompleter

    import fgnss

    assert set(fgnss.__all__) <= set(dir(fgnss))
    done = rlcompleter.Completer({"fgnss": fgnss})
    assert done.complete("fgnss.Pos", 0) == "fgnss.Positioner("
    assert done.complete("fgnss.sol", 0) == "fgnss.solve("


def test_the_detector_is_read_in_one_module() -> None:
    """`gating.detector` is compared in fgnss/gating/detectors.py only: everything else reads
    the detector's record (what it needs, how it labels), so adding one is one entry."""
    home = PKG / "gating" / "detectors.py"
    readers = []
    for name, path in modules().items():
        if path == home:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if (
                isinstance(node, ast.Attribute)
                and node.attr == "detector"
                and not (isinstance(node.value, ast.Name) and node.value.id == "self")
            ):
                readers.append(f"{name}:{node.lineno}")
    assert not readers, readers


def test_sources_import_no_stage() -> None:
    """`fgnss.sources` says where data comes from: it imports no stage (`fgnss.stages`, the
    gate, the graph, the LiDAR algorithms), so a new source cannot grow computing inside."""
    stage_pkgs = ("fgnss.stages", "fgnss.gating", "fgnss.graph", "fgnss.lidar")
    mods = modules()
    bad = [
        f"{name} imports {d}"
        for name, path in mods.items()
        if name.startswith("fgnss.sources")
        for d in sorted(imports_of(path, name))
        if d.startswith(stage_pkgs)
    ]
    assert not bad, bad
