"""The package's imports go down its layers and never round in a circle (issue #24, steps 2-3).

Every module of ``scara_drake`` is parsed with :mod:`ast`; every import statement counts,
at any depth (function-level imports too), absolute or relative. ``import scara_drake.a.b``
and ``from scara_drake.a import b`` (b a module) import ``a.b``; ``from scara_drake import
NAME`` imports the module that defines NAME when the package re-exports it (``_EXPORTS`` of
``scara_drake/__init__.py``, the ``from ... import`` lines of a subpackage's ``__init__``),
else the package itself. Imports made from strings at run time (the CLI's command modules,
the registry's ``"module:Class"`` entries, the package's lazy names) are not import
statements and are not counted; the registry's are checked by
tests/test_controller_contract.py.

The layout shows the layers: each layer is a subpackage of ``scara_drake`` (``scara_drake/sim/``
...), and a module's layer is the subpackage it is in. :data:`LAYERS` names them, lowest
first: a module may import modules of its own layer and of the layers before it. Only
``scara_drake/__init__.py`` and ``scara_drake/__main__.py`` stand at the top, in the layers
:data:`TOP_LEVEL` gives them. docs/ARCHITECTURE.md draws the same table. The exceptions the
code has today are listed, each with its reason, in :data:`ALLOWED_UPWARD` and
:data:`ALLOWED_CYCLE_EDGES`; an exception the code no longer needs fails too, so the lists
only shrink. A new module goes into the subpackage of its layer.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parents[1] / "scara_drake"
ARCHITECTURE = PACKAGE_DIR.parent / "docs" / "ARCHITECTURE.md"

#: the layers, lowest first: each is the subpackage ``scara_drake/<layer>/`` (module names are
#: relative to the package: ``sim.sensor``; a subpackage's ``__init__`` is the subpackage's name)
LAYERS = (
    # no numerics of the robot, no Drake systems: errors, numbers read from outside, files,
    # the state order, numba's lazy decorator, process set-up
    "base",
    # the per-sample arithmetic, written once (numba), and its compiled-ahead provider: they
    # know nothing of the systems (constants packed from plain parameters)
    "kernels",
    # the robot: URDF, parameters, Drake's plant, the analytic model, kinematics, the
    # cross-checks, and the joint references it is asked to follow (the setpoint tests, CSV;
    # tuning fits rho along them)
    "robot",
    # task space: waypoints -> a joint reference (IK and Toppra on the robot's model), below
    # the loop that follows it
    "planning",
    # Riccati, tuning, the registry, the controllers (LeafSystems)
    "control",
    # the H-inf Kalman filter (LeafSystem); it solves its Riccati equation with control.riccati
    "estimation",
    # one run: the scenario, the station (plant, sensor, actuators, stops, perturbations), the
    # reference side, the closed loop, simulate and its results (metrics, health, figures,
    # replay), and the LCM link that swaps the station for a robot's driver
    "sim",
    # many runs: specs, execution, cache, sweeps, the paper's tables and claims, the H-inf
    # claim checked at operating points along the references (hinf_norms), and the
    # pick-and-place cycle (a planned path run and measured)
    "studies",
    # measurement of the loops
    "perf",
    # what a user runs: the command line, teleoperation, Meshcat, the diagrams
    "app",
)

#: the modules at the top of the package -> their layer: ``scara_drake`` is __version__ and the
#: lazy public API (its names resolve to their modules, see the module docstring), ``__main__``
#: is ``python -m scara_drake``
TOP_LEVEL = {"scara_drake": "base", "__main__": "app"}

#: (importer, imported) imports that go up a layer today, each with its reason
ALLOWED_UPWARD = {
    # perf -> app: the bench times every subcommand's --help and reads their names from
    # cli.COMMANDS (function-level import in bench.bench_startup)
    ("perf.bench", "app.cli"),
}

#: (importer, imported) imports that close a circle today, each with its reason; the circle
#: check runs on the graph without them
ALLOWED_CYCLE_EDGES: set = set()  # none (sim.lcm_control, above closed_loop and simulate, broke the last)


def package_modules(package_dir: Path = PACKAGE_DIR) -> dict[str, Path]:
    """Dotted name (relative to the package; the package is its own name) -> file."""
    top = package_dir.name
    modules = {}
    for path in sorted(package_dir.rglob("*.py")):
        parts = list(path.relative_to(package_dir).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        modules[".".join(parts) or top] = path
    return modules


def _absolute(name: str, top: str) -> str:
    """A module's absolute dotted name (``top.a.b``) from its name in :func:`package_modules`."""
    return top if name == top else f"{top}.{name}"


def _reexports(tree: ast.Module, modules: set[str]) -> dict[str, str]:
    """NAME -> absolute module for the names a package's ``__init__`` re-exports: its
    ``from M import NAME`` lines and an ``_EXPORTS = {NAME: "module"}`` literal."""
    names = {}
    for node in tree.body:
        if isinstance(node, ast.ImportFrom) and node.module and not node.level:
            names.update({(a.asname or a.name): node.module for a in node.names if node.module in modules})
        elif (isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "_EXPORTS" for t in node.targets)
              and isinstance(node.value, ast.Dict)):
            names.update(ast.literal_eval(node.value))
    return names


def import_graph(package_dir: Path = PACKAGE_DIR) -> dict[tuple[str, str], str]:
    """(importer, imported) -> where (``file:line`` of the first such import), for every import
    of one package module by another (names as in :func:`package_modules`)."""
    top = package_dir.name
    modules = package_modules(package_dir)
    by_absolute = {_absolute(name, top): name for name in modules}
    trees = {name: ast.parse(path.read_text(encoding="utf-8"), str(path)) for name, path in modules.items()}
    reexports = {_absolute(name, top): _reexports(trees[name], set(by_absolute))
                 for name, path in modules.items() if path.name == "__init__.py"}

    def resolve(dotted: str) -> str | None:
        while dotted and dotted not in by_absolute:
            dotted = dotted.rpartition(".")[0]
        return dotted or None

    edges: dict[tuple[str, str], str] = {}
    for name, tree in trees.items():
        path = modules[name]
        own = _absolute(name, top).split(".")
        package = own if path.name == "__init__.py" else own[:-1]
        for node in ast.walk(tree):
            targets = []
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package[: len(package) - node.level + 1]
                    source = ".".join(base + ([node.module] if node.module else []))
                else:
                    source = node.module or ""
                for alias in node.names:
                    if f"{source}.{alias.name}" in by_absolute:
                        targets.append(f"{source}.{alias.name}")
                    else:
                        targets.append(reexports.get(source, {}).get(alias.name, source))
            for target in targets:
                if target.split(".")[0] != top:
                    continue
                resolved = resolve(target)
                if resolved is None or by_absolute[resolved] == name:
                    continue
                edges.setdefault((name, by_absolute[resolved]), f"{path.relative_to(package_dir.parent)}:{node.lineno}")
    return edges


def layer_of(modules, layers=LAYERS, top_level=None) -> dict[str, int]:
    """Module -> its layer's index: the layer of its subpackage (the first part of its name),
    or :data:`TOP_LEVEL`'s for a module at the top. Modules in no layer are left out."""
    top_level = TOP_LEVEL if top_level is None else top_level
    names, index = list(layers), {}
    for module in modules:
        layer = top_level.get(module, module.split(".")[0])
        if layer in names:
            index[module] = names.index(layer)
    return index


def _graph(edges) -> dict[str, set]:
    graph: dict[str, set] = {}
    for a, b in edges:
        graph.setdefault(a, set()).add(b)
        graph.setdefault(b, set())
    return graph


def components(edges) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan, iterative), sorted."""
    graph = _graph(edges)
    index, low, stack, on_stack, found = {}, {}, [], set(), []
    for root in sorted(graph):
        if root in index:
            continue
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        work = [(root, iter(sorted(graph[root])))]
        while work:
            v, successors = work[-1]
            for w in successors:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    component = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        component.append(w)
                        if w == v:
                            break
                    if len(component) > 1:
                        found.append(sorted(component))
    return sorted(found)


def circles(edges) -> list[list[str]]:
    """One circle per component of :func:`components`: a shortest one through its first
    module, as the path of imports that returns to it (``a -> b -> a``)."""
    graph, paths = _graph(edges), []
    for component in components(edges):
        start, members = component[0], set(component)
        previous, frontier = {start: None}, [start]
        while not any(start in graph[a] for a in frontier):  # breadth first within the component
            reached = []
            for a in frontier:
                for b in sorted(graph[a] & members):
                    if b not in previous:
                        previous[b] = a
                        reached.append(b)
            frontier = reached
        path = [start, next(a for a in frontier if start in graph[a])]
        while previous[path[-1]] is not None:
            path.append(previous[path[-1]])
        paths.append(path[::-1])
    return paths


def upward_imports(edges, layers=LAYERS, allowed=frozenset(), top_level=None) -> list[str]:
    """One line for each import of a higher layer that is not in ``allowed``."""
    layer = layer_of({m for edge in edges for m in edge}, layers, top_level)
    names = list(layers)
    return [f"{a} ({names[layer[a]]}) imports {b} ({names[layer[b]]}) at {where}"
            for (a, b), where in sorted(edges.items())
            if a in layer and b in layer and layer[b] > layer[a] and (a, b) not in allowed]


def test_every_module_is_in_a_layer():
    """Every module is in the subpackage of a layer, or one of :data:`TOP_LEVEL`; every layer
    is a subpackage (with its ``__init__``)."""
    modules = set(package_modules())
    placed = layer_of(modules)
    assert not sorted(modules - set(placed)), (
        f"modules in no layer (move them into the subpackage of their layer, scara_drake/<layer>/, "
        f"LAYERS in tests/test_layers.py; and draw them in docs/ARCHITECTURE.md): {sorted(modules - set(placed))}")
    assert not sorted(set(LAYERS) - modules), f"layers without their subpackage: {sorted(set(LAYERS) - modules)}"
    assert not sorted(set(TOP_LEVEL) - modules), f"TOP_LEVEL names modules that do not exist: " \
                                                 f"{sorted(set(TOP_LEVEL) - modules)}"
    assert set(TOP_LEVEL.values()) <= set(LAYERS)


def test_no_import_circle():
    edges = set(import_graph()) - ALLOWED_CYCLE_EDGES
    found = [f"{' -> '.join(circle)}  (the modules that import each other: {', '.join(component)})"
             for circle, component in zip(circles(edges), components(edges))]
    assert not found, "import circles:\n" + "\n".join(found)


def test_no_import_goes_up_a_layer():
    lines = upward_imports(import_graph(), allowed=ALLOWED_UPWARD)
    assert not lines, "imports that go up a layer (see LAYERS in tests/test_layers.py):\n" + "\n".join(lines)


def test_every_exception_is_still_needed():
    """An exception the code no longer has is removed from the list (so it only shrinks)."""
    edges = import_graph()
    layer = layer_of(package_modules())
    for a, b in sorted(ALLOWED_UPWARD):
        assert (a, b) in edges, f"ALLOWED_UPWARD: {a} no longer imports {b}: remove the exception"
        assert layer[b] > layer[a], f"ALLOWED_UPWARD: {a} -> {b} no longer goes up a layer: remove the exception"
    together = components(edges)
    for a, b in sorted(ALLOWED_CYCLE_EDGES):
        assert (a, b) in edges, f"ALLOWED_CYCLE_EDGES: {a} no longer imports {b}: remove the exception"
        assert any(a in c and b in c for c in together), (
            f"ALLOWED_CYCLE_EDGES: {a} -> {b} closes no circle any more: remove the exception")


def drawn_layers(text: str, modules) -> dict[str, set]:
    """Layer -> modules as the first drawing of docs/ARCHITECTURE.md names them: a line starts
    with its layer's name (continuation lines with spaces), the modules stand in the column
    after it up to a gap of two spaces, by their names in the layer's subpackage (``sensor``
    for ``sim.sensor``); ``commands/*`` is the package ``commands`` and its modules; the
    modules at the top of the package are ``__init__`` and ``__main__``."""
    drawing = text.split("```")[1]
    chunks: dict[str, list] = {}
    layer = None
    for line in drawing.splitlines():
        head, body = line[:14].strip(), line[14:]
        if head in LAYERS:
            layer = head
        elif head or layer is None:
            continue
        chunks.setdefault(layer, []).append(re.split(r"\s{2,}", body.strip())[0])
    drawn = {}
    for layer, parts in chunks.items():
        names = {n.strip() for n in " ".join(parts).split(",") if n.strip()}
        for name in [n for n in names if n.endswith("/*")]:
            names.remove(name)
            package = name[:-2]
            names |= {package} | {m for m in modules if m.startswith(package + ".")}
        drawn[layer] = names
    return drawn


def layer_members(modules) -> dict[str, set]:
    """Layer -> its modules as the drawing names them (see :func:`drawn_layers`)."""
    members: dict[str, set] = {layer: set() for layer in LAYERS}
    for module in modules:
        if module in TOP_LEVEL:
            members[TOP_LEVEL[module]].add("__init__" if module == PACKAGE_DIR.name else module)
        elif "." in module and module.split(".")[0] in members:
            members[module.split(".")[0]].add(module.split(".", 1)[1])
    return members


def test_the_architecture_page_draws_these_layers():
    modules = package_modules()
    members = layer_members(modules)
    drawn = drawn_layers(ARCHITECTURE.read_text(encoding="utf-8"),
                         {m.split(".", 1)[1] for m in modules if "." in m})
    assert list(drawn) == list(reversed(LAYERS)), "docs/ARCHITECTURE.md draws the layers top down, as LAYERS"
    for layer in LAYERS:
        assert drawn[layer] == members[layer], (
            f"docs/ARCHITECTURE.md, layer {layer}: missing {sorted(members[layer] - drawn[layer])}, "
            f"not in scara_drake/{layer}/ {sorted(drawn[layer] - members[layer])}")


def test_the_parser_sees_every_kind_of_import():
    """Function-level, ``from scara_drake.<layer> import module`` and re-exported names are edges."""
    edges = import_graph()
    assert ("sim.closed_loop", "sim.lcm_interface") in edges     # inside build_closed_loop
    assert ("perf.bench", "studies.reproduce") in edges          # in a function: `from scara_drake.studies import ...`
    assert ("app.cli", "scara_drake") in edges                   # `from scara_drake import __version__`
    assert ("app.commands.tune", "control.tuning") in edges      # `from scara_drake.control import registry, tuning`


def test_the_check_finds_a_circle_and_an_upward_import(tmp_path):
    """On a package made here: a relative import, a function-level one, a re-exported name."""
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text('_EXPORTS = {"run": "pkg.high"}\n')
    (pkg / "low.py").write_text("def f():\n    from pkg import run\n")          # up, via the package's name
    (pkg / "high.py").write_text("from . import low\nfrom pkg.sub import thing\n")
    (pkg / "sub" / "__init__.py").write_text("from pkg.sub.thing import Thing\n")
    (pkg / "sub" / "thing.py").write_text("import pkg.high\n")                  # high -> sub.thing -> high
    edges = import_graph(pkg)
    assert set(edges) == {("low", "high"), ("high", "low"), ("high", "sub.thing"), ("sub", "sub.thing"),
                          ("sub.thing", "high")}
    assert edges[("low", "high")] == "pkg/low.py:2"
    # the layers of this package: the subpackage "sub" is the upper one; "low" and "high" stand
    # at the top, in base and in sub
    layers, top_level = ("base", "sub"), {"pkg": "base", "low": "base", "high": "sub"}
    assert upward_imports(edges, layers, top_level=top_level) == ["low (base) imports high (sub) at pkg/low.py:2"]
    assert upward_imports(edges, layers, allowed={("low", "high")}, top_level=top_level) == []
    assert layer_of(package_modules(pkg), layers, top_level) == {"pkg": 0, "low": 0, "sub": 1, "sub.thing": 1,
                                                                 "high": 1}
    assert components(edges) == [["high", "low", "sub.thing"]]
    assert circles(edges) == [["high", "low", "high"]]
    assert circles(set(edges) - {("high", "low")}) == [["high", "sub.thing", "high"]]
    assert circles(set(edges) - {("high", "low"), ("sub.thing", "high")}) == []
