"""The package's layers (docs/design.md §7): ops < core < march < fit, each importing only the
layers below it; no import circle between modules (imports inside functions included, those
under ``TYPE_CHECKING`` aside); no private name of one module imported by another."""
import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "torchvol"
LAYERS = {"ops": 0, "core": 1, "march": 2, "fit": 3}


def _modules():
    """{dotted name: (path, package parts)} of every module under torchvol/ but the root's."""
    found = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = ["torchvol", *path.relative_to(PACKAGE).with_suffix("").parts]
        package = parts[:-1]
        name = ".".join(package if parts[-1] == "__init__" else parts)
        found[name] = (path, package)
    return found


def _imports(path, package):
    """(target module or package, imported names, whether only for type checking) of every
    ``from torchvol... import`` in a file."""
    tree = ast.parse(path.read_text())
    typing_only = {id(node) for block in ast.walk(tree) if isinstance(block, ast.If)
                   and getattr(block.test, "id", "") == "TYPE_CHECKING" for node in ast.walk(block)}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                target = package[: len(package) - (node.level - 1)] + (node.module.split(".") if node.module else [])
            else:
                target = (node.module or "").split(".")
            if target[0] == "torchvol":
                yield ".".join(target), [alias.name for alias in node.names], id(node) in typing_only


def _graph():
    modules = _modules()
    graph = {}
    for name, (path, package) in modules.items():
        deps = set()
        for target, names, typing_only in _imports(path, package):
            if typing_only:
                continue
            for imported in names:
                candidate = f"{target}.{imported}"
                deps.add(candidate if candidate in modules or candidate == "torchvol._C" else target)
        graph[name] = deps - {name}
    return graph


def test_layers_import_only_those_below():
    upward = []
    for name, deps in _graph().items():
        parts = name.split(".")
        if len(parts) < 2 or parts[1] not in LAYERS:
            continue  # the root package re-exports every layer
        for dep in deps:
            dep_parts = dep.split(".")
            if dep == "torchvol._C":
                continue
            if len(dep_parts) < 2 or dep_parts[1] not in LAYERS or LAYERS[dep_parts[1]] > LAYERS[parts[1]]:
                upward.append(f"{name} imports {dep}")
    assert not upward, "\n".join(upward)


def test_no_import_circle():
    graph = _graph()
    circles = []
    for start in graph:
        stack, seen = [(start, [start])], set()
        while stack:
            node, path = stack.pop()
            for dep in graph.get(node, ()):
                if dep == start:
                    circles.append(" -> ".join(path + [dep]))
                elif dep not in seen and dep in graph:
                    seen.add(dep)
                    stack.append((dep, path + [dep]))
    assert not circles, "\n".join(sorted(set(circles)))


def test_no_private_name_crosses_modules():
    crossing = []
    for name, (path, package) in _modules().items():
        for target, names, _ in _imports(path, package):
            crossing += [f"{name} imports {target}.{n}" for n in names if n.startswith("_") and not n.startswith("__") and n != "_C"]
    assert not crossing, "\n".join(crossing)
