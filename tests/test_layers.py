"""The import contract of the package: layers, no cycles, no private names across modules.

Layers, bottom to top; a module imports only from its own package and the layers below,
never from a sibling package of its own layer (controller and emulator meet on the bus):

    errors, argtypes, realtime, threadlimit, numba_start  <  protocol, plant
    <  controller, emulator  <  simulation, telemetry  <  analysis  <  sweep  <  commands
    <  __main__

Every import counts, the ones inside functions too; a private name (``_x``) of another
module is neither imported nor reached through the module (``mod._x``).
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

import servohil

LAYERS = (
    ("errors", "argtypes", "realtime", "threadlimit", "numba_start"),
    ("protocol", "plant"),
    ("controller", "emulator"),
    ("simulation", "telemetry"),
    ("analysis",),
    ("sweep",),
    ("commands",),
    ("__main__",),
)


def _module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(root: Path, path: Path) -> list[tuple[int, str, list[str]]]:
    """(line, imported module, names taken from it) for every import of the file."""
    module = _module_name(root, path)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name, []) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            out.append((node.lineno, name, [a.name for a in node.names]))
    return out


def _private_attributes(path: Path, aliases: dict[str, str]) -> list[tuple[int, str, str]]:
    """(line, module, name) of each ``alias._name`` where alias is an imported module."""
    out = []
    tree = ast.parse(path.read_text(), str(path))
    aliases = dict(aliases)
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            aliases.update({a.asname: a.name for a in node.names if a.asname})
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                and node.value.id in aliases and node.attr.startswith("_")
                and not node.attr.startswith("__")):
            out.append((node.lineno, aliases[node.value.id], node.attr))
    return out


def check(root: Path, layers=LAYERS) -> list[str]:
    """Every breach of the contract under the package directory ``root``."""
    top = root.name
    rank = {pkg: i for i, names in enumerate(layers) for pkg in names}
    files = {_module_name(root, p): p for p in root.rglob("*.py")}
    problems = []
    graph: dict[str, set[str]] = defaultdict(set)
    for module, path in sorted(files.items()):
        if module == top:
            continue
        here = module.split(".")[1]
        aliases: dict[str, str] = {}
        for line, name, names in _imports(root, path):
            if name != top and not name.startswith(top + "."):
                continue
            targets = [f"{name}.{n}" if f"{name}.{n}" in files else name for n in names] or [name]
            for target in targets:
                if target == top:  # `from servohil import x`: x's package is what counts
                    continue
                graph[module].add(target)
                there = target.split(".")[1]
                where = f"{path.relative_to(root.parent)}:{line}"
                if there not in rank or here not in rank:
                    problems.append(f"{where}: {module} -> {target}: package not in a layer")
                elif there != here and rank[there] >= rank[here]:
                    problems.append(f"{where}: {module} -> {target}: against the layers")
            for n in names:
                if f"{name}.{n}" in files:
                    aliases[n] = f"{name}.{n}"
                if n.startswith("_") and not n.startswith("__") and name != module:
                    problems.append(f"{path.relative_to(root.parent)}:{line}: {module} imports "
                                    f"the private name {n} of {name}")
        for line, target, n in _private_attributes(path, aliases):
            problems.append(f"{path.relative_to(root.parent)}:{line}: {module} uses the "
                            f"private name {n} of {target}")
    problems += [f"import cycle: {' -> '.join(c)}" for c in _cycles(graph, set(files))]
    return problems


def _cycles(graph: dict[str, set[str]], modules: set[str]) -> list[list[str]]:
    """One cycle per strongly connected group of modules (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    found = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in modules:
                continue
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                on.discard(w)
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                found.append(sorted(group))

    for v in sorted(modules):
        if v not in index:
            visit(v)
    return found


def test_the_package_holds_its_layers():
    problems = check(Path(servohil.__file__).parent)
    assert not problems, "\n".join(problems)


def _package(tmp_path: Path, files: dict[str, str]) -> Path:
    root = tmp_path / "servohil"
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return root


def test_an_import_against_the_layers_is_caught(tmp_path):
    root = _package(tmp_path, {
        "__init__.py": "", "protocol/__init__.py": "", "controller/__init__.py": "",
        "emulator/__init__.py": "",
        "protocol/frames.py": "def f():\n    from servohil.controller import law\n",
        "controller/law.py": "from servohil.protocol import frames\n",
        "emulator/drive.py": "from servohil.controller.law import step\n",
    })
    problems = check(root)
    assert any("protocol/frames.py:2" in p and "against the layers" in p for p in problems)
    assert any("emulator/drive.py:1" in p and "against the layers" in p for p in problems)
    assert any(p.startswith("import cycle:") for p in problems)


def test_a_private_name_across_modules_is_caught(tmp_path):
    root = _package(tmp_path, {
        "__init__.py": "", "controller/__init__.py": "",
        "controller/main.py": "def _human(s):\n    return s\n",
        "controller/run.py": "from servohil.controller.main import _human\n",
    })
    assert check(root) == ["servohil/controller/run.py:1: servohil.controller.run imports the "
                           "private name _human of servohil.controller.main"]
