"""The package's layering: no import cycle anywhere in rolle/, and the front-ends stay adapters.

Imports are read from the source (the AST), including those inside functions and
under `if TYPE_CHECKING:`, so a cycle hidden behind a lazy import or a type hint is
found too: a module that names another's types depends on it.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import rolle

ROOT = Path(rolle.__file__).resolve().parent


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in ROOT.rglob("*.py")}


def _imports(name: str, path: Path, known: set[str]) -> set[str]:
    """The rolle modules `name` imports (a `from pkg import sub` of a submodule names the submodule)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name in known:
                    found.add(alias.name)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                target = ".".join([*base, node.module] if node.module else base)
            else:
                target = node.module or ""
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                if sub in known:
                    found.add(sub)
                elif target in known:
                    found.add(target)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    found.discard(name)
    return found


def import_graph() -> dict[str, set[str]]:
    modules = _modules()
    known = set(modules)
    return {name: _imports(name, path, known) for name, path in modules.items()}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def strong(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                strong(w)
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
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            strong(v)
    return out


def test_no_import_cycle_anywhere_in_the_package():
    assert cycles(import_graph()) == []


def test_the_cycle_finder_finds_a_cycle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_the_graph_sees_imports_inside_functions():
    graph = import_graph()
    assert "rolle.server" in graph["rolle.daemon"]  # imported lazily, to start it


def test_front_ends_do_not_import_the_daemon_or_each_other():
    graph = import_graph()
    adapters = [m for m in ("rolle.server", "rolle.pilot.local", "rolle.mqtt") if m in graph]
    assert "rolle.server" in adapters and "rolle.pilot.local" in adapters
    for adapter in adapters:
        assert "rolle.daemon" not in graph[adapter], adapter
        for other in adapters:
            assert other not in graph[adapter], f"{adapter} imports {other}"


def test_lower_layers_never_import_higher_ones():
    graph = import_graph()
    higher = {"rolle.daemon", "rolle.server", "rolle.car", "rolle.drive", "rolle.sim"}
    for module, imported in graph.items():
        if module.startswith(("rolle.hw", "rolle.pipeline")):
            bad = {m for m in imported if any(m == h or m.startswith(h + ".") for h in higher)}
            assert not bad, f"{module} imports {sorted(bad)}"


def test_only_the_web_front_end_imports_aiohttp_web():
    for path in ROOT.rglob("*.py"):
        text = path.read_text(encoding="utf-8")
        if (
            "from aiohttp import" in text
            and "web" in text.split("from aiohttp import", 1)[1].split("\n")[0]
        ):
            assert path.name == "server.py", path


def _inline_codes(path: Path) -> list[tuple[int, str]]:
    """String constants in `path` spelled like one of the car's codes (docstrings aside)."""
    from rolle.car import codes

    known = set(codes.REFUSALS) | set(codes.FAILSAFES)
    tree = ast.parse(path.read_text(encoding="utf-8"))
    docstrings = {
        id(node.body[0].value)
        for node in ast.walk(tree)
        if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef)
        and node.body
        and isinstance(node.body[0], ast.Expr)
        and isinstance(node.body[0].value, ast.Constant)
    }
    return [
        (node.lineno, node.value)
        for node in ast.walk(tree)
        if isinstance(node, ast.Constant)
        and isinstance(node.value, str)
        and node.value in known
        and id(node) not in docstrings
    ]


def test_the_adapters_name_every_code_by_its_constant_in_rolle_car_codes():
    paths = [ROOT / "server.py", ROOT / "mqtt.py", *sorted((ROOT / "pilot").rglob("*.py"))]
    found = {str(p.relative_to(ROOT)): _inline_codes(p) for p in paths}
    # The MQTT status topic's offline "reason" (docs/mqtt.md) is a word of its own, not a code.
    found["mqtt.py"] = [hit for hit in found["mqtt.py"] if hit[1] != "shutdown"]
    assert {p: hits for p, hits in found.items() if hits} == {}


def test_the_inline_code_finder_finds_one(tmp_path):
    path = tmp_path / "adapter.py"
    path.write_text('"""Says stop_pressed."""\nX = "stop_pressed"\nY = "stop pressed"\n')
    assert _inline_codes(path) == [(2, "stop_pressed")]


def test_every_public_name_of_rolle_car_can_be_imported():
    import rolle.car

    # A fresh interpreter: `codes` must load through the package, not because a test did.
    script = "from rolle.car import *; print(sorted(n for n in dir() if not n.startswith('_')))"
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "'codes'" in out.stdout and "'Car'" in out.stdout
    assert sorted(rolle.car.__all__) == sorted([*rolle.car._NAMES, "codes"])
    tree = ast.parse((ROOT / "car" / "__init__.py").read_text(encoding="utf-8"))
    (value,) = [
        n.value
        for n in tree.body
        if isinstance(n, ast.Assign) and any(getattr(t, "id", "") == "__all__" for t in n.targets)
    ]
    assert isinstance(value, ast.List) and all(isinstance(e, ast.Constant) for e in value.elts)


CAR_INSIDES = {"runs", "models", "recorder", "wheels", "control", "autopilot", "autonomy", "links"}


def _reaches_into_the_car(path: Path) -> list[tuple[int, str]]:
    """`car.X` (or `self.car.X`) for one of the car's insides or a private name, and any
    change of a car attribute (`car.viewers += 1`)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))

    def is_car(node: ast.AST) -> bool:
        return (isinstance(node, ast.Name) and node.id == "car") or (
            isinstance(node, ast.Attribute) and node.attr == "car"
        )

    found = []
    for node in ast.walk(tree):
        inside = CAR_INSIDES | {"mode"}
        if (
            isinstance(node, ast.Attribute)
            and is_car(node.value)
            and (node.attr in inside or node.attr.startswith("_"))
        ):
            found.append((node.lineno, node.attr))
        if isinstance(node, ast.AugAssign | ast.Assign):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            for t in targets:
                if isinstance(t, ast.Attribute) and is_car(t.value):
                    found.append((node.lineno, f"{t.attr} changed"))
    return sorted(set(found))


def test_the_adapters_use_only_the_cars_public_api():
    # rolle/pilot/session.py's `car` is the Pilot's view of a remote car, not a Car.
    paths = [ROOT / "server.py", ROOT / "mqtt.py", ROOT / "pilot" / "local.py"]
    found = {p.name: _reaches_into_the_car(p) for p in paths}
    assert {name: hits for name, hits in found.items() if hits} == {}


def test_the_reach_finder_finds_a_reach(tmp_path):
    path = tmp_path / "adapter.py"
    path.write_text("car.runs.path(x)\nself.car.viewers += 1\ncar.snapshot()\nif car.mode: pass\n")
    assert _reaches_into_the_car(path) == [(1, "runs"), (2, "viewers changed"), (4, "mode")]


def _private_imports(name: str, path: Path) -> list[str]:
    """`from rolle.x import _y` in module `name`, for another module's private `_y`."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("rolle"):
            found += [
                f"{node.module}.{a.name}"
                for a in node.names
                if a.name.startswith("_") and not a.name.startswith("__") and node.module != name
            ]
    return found


def test_no_module_imports_another_modules_private_name():
    found = {name: _private_imports(name, path) for name, path in _modules().items()}
    assert {name: hits for name, hits in found.items() if hits} == {}


def test_the_private_import_finder_finds_one(tmp_path):
    path = tmp_path / "m.py"
    path.write_text("from rolle.hw.camera import _Pacer, rotate\nfrom rolle.m import _own\n")
    assert _private_imports("rolle.m", path) == ["rolle.hw.camera._Pacer"]


def test_the_simulator_and_gym_do_not_import_the_composition_module():
    graph = import_graph()
    for module, imported in graph.items():
        if module.startswith(("rolle.sim", "rolle.gym")):
            assert "rolle.hardware" not in imported, module
