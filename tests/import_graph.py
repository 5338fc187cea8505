"""The project's package import graph, read from the source with `ast` (nothing is imported).

    python -m tests.import_graph            # package edges with counts, then function-level imports

`tests/test_import_graph.py` checks the same graph against the layer rules; this module must never
import the packages it inspects (a cycle or a heavy dependency would hide behind the import).
"""

from __future__ import annotations

import ast
import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("common", "protocol", "formats", "capture_node", "solver_node", "viewer", "trainer", "facecap", "bench")


@dataclass(frozen=True)
class Import:
    source: Path  # the importing file, relative to the repository root
    line: int
    module: str  # the imported module's dotted name
    nested: bool  # inside a function or method body rather than at module level

    @property
    def importer(self) -> str:
        return self.source.parts[0]

    @property
    def imported(self) -> str:
        return self.module.split(".")[0]


def _modules(node: ast.AST) -> list[str]:
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names]
    if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
        return [node.module]
    return []


def _walk(tree: ast.AST, source: Path) -> list[Import]:
    found: list[Import] = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inside = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            for module in _modules(child):
                found.append(Import(source, child.lineno, module, in_function))
            visit(child, inside)

    visit(tree, False)
    return found


def all_imports(root: Path = ROOT) -> list[Import]:
    """Every absolute import (ours, third-party, standard library) of every module of our packages."""
    out = []
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
            out.extend(_walk(tree, path.relative_to(root)))
    return out


def project_imports(root: Path = ROOT) -> list[Import]:
    """Every import of one of the project's own packages, from every module of those packages."""
    return [i for i in all_imports(root) if i.imported in PACKAGES]


def package_edges(imports: list[Import]) -> Counter[tuple[str, str]]:
    return Counter((i.importer, i.imported) for i in imports if i.importer != i.imported)


def module_name(source: Path) -> str:
    """trainer/training/data.py -> trainer.training.data; a package's __init__.py -> the package."""
    parts = source.with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def module_edges(root: Path = ROOT, within: str = "") -> dict[str, set[str]]:
    """importer module -> the modules it imports (at the top or inside functions), both under `within`.

    `from package import name` counts as an import of package.name where that is a module of ours."""
    edges: dict[str, set[str]] = {}
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            source = path.relative_to(root)
            importer = module_name(source)
            if not importer.startswith(within):
                continue
            targets = edges.setdefault(importer, set())
            tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
            for node in ast.walk(tree):
                for module in _modules(node):
                    names = [a.name for a in node.names] if isinstance(node, ast.ImportFrom) else []
                    submodules = [f"{module}.{n}" for n in names if _is_module(root, f"{module}.{n}")]
                    for target in submodules or [module]:
                        if target.startswith(within) and target != importer:
                            targets.add(target)
    return edges


def _is_module(root: Path, dotted: str) -> bool:
    path = root.joinpath(*dotted.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Every import cycle (as the module path a -> b -> ... -> a), each found once, by depth-first search."""
    found, state = [], {}  # state: 1 on the current path, 2 done

    def visit(module: str, path: list[str]) -> None:
        state[module] = 1
        for target in sorted(edges.get(module, ())):
            if state.get(target) == 1:
                found.append(path[path.index(target) :] + [target])
            elif target not in state:
                visit(target, [*path, target])
        state[module] = 2

    for module in sorted(edges):
        if module not in state:
            visit(module, [module])
    return found


def main() -> int:
    imports = project_imports()
    edges = package_edges(imports)
    print("package edges (importer -> imported: import statements)")
    for (a, b), n in sorted(edges.items()):
        print(f"  {a:13s} -> {b:13s} {n:4d}")
    nested = [i for i in imports if i.nested]
    print(f"\nfunction-level imports of the project's own modules: {len(nested)}")
    for i in nested:
        print(f"  {i.source}:{i.line}  {i.module}")
    loops = cycles(module_edges())
    print(f"\nmodule import cycles: {len(loops)}")
    for loop in loops:
        print("  " + " -> ".join(loop))
    return 0


if __name__ == "__main__":
    sys.exit(main())
