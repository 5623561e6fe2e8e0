"""The house's layers: the package's folders form a stack (observers at the bottom, the
applications at the top) and no module imports one of a higher layer, or the package facade
(``momobs_jax``) from inside; no import cycles, lazy imports (inside functions) included."""

import ast
from pathlib import Path

import momobs_jax

ROOT = Path(momobs_jax.__file__).parent
#: layer of each top-level room (a module or a folder), bottom first
LAYERS = [
    {"_types", "_checks", "_atomic", "_signing", "_toml", "_cbuild", "_mjx", "_version"},
    {"observers", "metrics", "detection"},
    {"theory", "robots"},
    {"sim", "contact"},
    {"logs", "gains_file", "runs"},
    {"studies", "tuning", "export"},
    {"apps"},
]
LAYER = {room: i for i, rooms in enumerate(LAYERS) for room in rooms}


def modules():
    for path in sorted(ROOT.rglob("*.py")):
        rel = path.relative_to(ROOT).with_suffix("")
        parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
        yield ".".join(("momobs_jax", *parts)), path


def imports(name: str, path: Path):
    """Every momobs_jax module ``path`` imports, anywhere in the file (lazy ones too)."""
    tree = ast.parse(path.read_text())
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("momobs_jax"):
                    yield a.name
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(up + ([base] if base else []))
            if base.startswith("momobs_jax"):
                folder = ROOT.joinpath(*base.split(".")[1:])
                for a in node.names:  # from a package import a submodule: that module
                    sub = folder / a.name
                    is_module = sub.is_dir() or sub.with_suffix(".py").exists()
                    yield f"{base}.{a.name}" if is_module else base


def room(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else None


def test_no_module_imports_a_higher_layer_or_the_facade():
    bad = []
    for name, path in modules():
        here = room(name)
        if here is None:  # the facade itself
            continue
        for target in imports(name, path):
            there = room(target)
            if there is None:
                bad.append(f"{name} imports the package facade momobs_jax")
            elif there != here and LAYER[there] > LAYER[here]:
                bad.append(f"{name} (layer {LAYER[here]}) imports {target} (layer {LAYER[there]})")
    assert not bad, "\n".join(bad)


def test_every_room_has_a_layer():
    rooms = {room(name) for name, _ in modules()} - {None}
    assert rooms <= set(LAYER), sorted(rooms - set(LAYER))


def test_no_import_cycles():
    graph = {name: set(imports(name, path)) for name, path in modules()}
    graph = {k: {t for t in v if t in graph and t != k} for k, v in graph.items()}
    seen, stack, cycles = set(), [], []

    def visit(node):
        if node in stack:
            cycles.append(stack[stack.index(node) :] + [node])
            return
        if node in seen:
            return
        seen.add(node)
        stack.append(node)
        for nxt in sorted(graph[node]):
            visit(nxt)
        stack.pop()

    for node in sorted(graph):
        visit(node)
    assert not cycles, "\n".join(" -> ".join(c) for c in cycles[:10])
