"""The folder import graph of the project, and its cycles.

    python tools/import_graph.py [--with-tests] [--files]

Every .py file under qvla_compiler/, passes/, runtime/, models/ and bench/ is parsed (ast, not
imported) and every import statement in it is counted, at any nesting level (function-local and
``try``/``if`` imports included), plus ``importlib.import_module("...")`` / ``__import__("...")``
calls with a literal name. Each folder is one node (a sub-folder is its own node: runtime/envs
is not runtime). Installed names are mapped to folders through pyproject.toml's
``[tool.setuptools] package-dir`` (qvla_compiler.runtime.envs.* -> runtime/envs); names on
pytest's ``pythonpath`` (tests/ir_testing) and sibling modules of a script folder without an
``__init__.py`` (bench/run.py's ``from baselines import ...``) resolve to their folder too.

Only the named module counts: ``import qvla_compiler.runtime.policy`` is an edge to runtime, not
also to qvla_compiler, whose __init__ Python runs first. Imports inside a folder are not edges.

Test modules (pytest's ``python_files`` patterns from pyproject.toml, e.g. passes/*_test.py, and
conftest.py) are left out like tests/ itself unless --with-tests is given: they are not part of
the layering (a pass test may drive the whole pipeline).

Prints the folder edges with their import counts, internal names that resolve to no file
(stale imports), dynamic imports whose name is not a literal (not in the graph), and every
cycle: a strongly connected component of more than one folder, with the imports that close it.
Exit status 1 if there is a cycle.
"""

from __future__ import annotations

import argparse
import ast
import fnmatch
import sys
import tomllib
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCANNED = ("qvla_compiler", "passes", "runtime", "models", "bench")
SKIP_DIRS = {"__pycache__", "results"}


@dataclass(frozen=True)
class Import:
    file: str  # relative to the root, posix
    line: int
    name: str  # the absolute module name as written (relative imports resolved)
    target: str | None  # the folder node it resolves to, None if outside the project


@dataclass
class Graph:
    nodes: set[str] = field(default_factory=set)
    edges: dict[tuple[str, str], list[Import]] = field(default_factory=lambda: defaultdict(list))
    unresolved: list[Import] = field(default_factory=list)  # internal names that map to no file
    dynamic: list[tuple[str, int]] = field(default_factory=list)  # import_module(<not a literal>)
    files: int = 0

    def cycles(self) -> list[list[str]]:
        """Strongly connected components of more than one node, each sorted, sorted by first node."""
        succ: dict[str, set[str]] = defaultdict(set)
        for a, b in self.edges:
            succ[a].add(b)
        index: dict[str, int] = {}
        low: dict[str, int] = {}
        stack: list[str] = []
        on_stack: set[str] = set()
        out: list[list[str]] = []

        def connect(v: str) -> None:  # Tarjan; the graph has a dozen nodes, recursion is fine
            index[v] = low[v] = len(index)
            stack.append(v)
            on_stack.add(v)
            for w in sorted(succ[v]):
                if w not in index:
                    connect(w)
                    low[v] = min(low[v], low[w])
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))

        for v in sorted(self.nodes | set(succ)):
            if v not in index:
                connect(v)
        return sorted(out)


class Resolver:
    """Maps absolute module names to folder nodes (paths relative to the root, posix)."""

    def __init__(self, root: Path):
        self.root = root
        cfg = tomllib.loads((root / "pyproject.toml").read_text())
        pkg_dir = cfg.get("tool", {}).get("setuptools", {}).get("package-dir", {})
        self.packages = {name: Path(folder) for name, folder in pkg_dir.items() if name}
        pytest_cfg = cfg.get("tool", {}).get("pytest", {}).get("ini_options", {})
        self.pythonpath = [Path(p) for p in pytest_cfg.get("pythonpath", [])]
        self.test_patterns = list(pytest_cfg.get("python_files", ["test_*.py", "*_test.py"])) + ["conftest.py"]
        self.internal_tops = {name.split(".")[0] for name in self.packages}

    def is_test(self, rel: Path) -> bool:
        return any(fnmatch.fnmatch(rel.name, p) for p in self.test_patterns)

    def module_of(self, rel: Path) -> str | None:
        """Installed module name of a file (None for scripts in folders that are not packages)."""
        folder = rel.parent
        for name, pdir in sorted(self.packages.items(), key=lambda kv: -len(kv[1].parts)):
            if folder == pdir:
                return name if rel.name == "__init__.py" else f"{name}.{rel.stem}"
            if pdir in folder.parents:
                rest = folder.relative_to(pdir).parts
                base = ".".join((name, *rest))
                return base if rel.name == "__init__.py" else f"{base}.{rel.stem}"
        # not installed: a package by its __init__.py files up from the root (bench.stages.calib)
        parts = folder.parts
        if parts and all((self.root.joinpath(*parts[:k]) / "__init__.py").is_file() for k in range(1, len(parts) + 1)):
            return ".".join(parts) if rel.name == "__init__.py" else ".".join((*parts, rel.stem))
        return None

    def installed(self, rel: Path) -> bool:
        return any(rel.parent == pdir or pdir in rel.parent.parents for pdir in self.packages.values())

    def _file(self, folder: Path, parts: list[str]) -> Path | None:
        """folder/parts... as a module file, package or namespace folder, relative to the root."""
        path = folder.joinpath(*parts)
        for cand in (path.with_suffix(".py") if parts else None, path / "__init__.py"):
            if cand is not None and (self.root / cand).is_file():
                return cand
        return path if parts and (self.root / path).is_dir() else None

    def locate(self, name: str, script_dir: Path | None) -> Path | None:
        """The file (or folder) of the module ``name``, or None if it is not the project's."""
        parts = name.split(".")
        best = None
        for pkg, pdir in self.packages.items():
            pparts = pkg.split(".")
            if parts[: len(pparts)] == pparts and (best is None or len(pparts) > len(best[0].split("."))):
                best = (pkg, pdir)
        if best is not None:
            return self._file(best[1], parts[len(best[0].split(".")):])
        # not an installed name: the script's own folder, then pytest's pythonpath, then the root
        for folder in ([script_dir] if script_dir is not None else []) + self.pythonpath + [Path(".")]:
            found = self._file(folder, parts)
            if found is not None:
                return found
        return None

    def node(self, located: Path) -> str:
        folder = located.parent if located.suffix == ".py" else located
        return folder.as_posix()

    def internal(self, name: str) -> bool:
        return name.split(".")[0] in self.internal_tops


def _imports(tree: ast.AST, module: str | None, is_package: bool):
    """(line, absolute name, alias names or None) of every import in the tree, at any depth."""
    for n in ast.walk(tree):
        if isinstance(n, ast.Import):
            for a in n.names:
                yield n.lineno, a.name, None
        elif isinstance(n, ast.ImportFrom):
            if n.level:
                if module is None:
                    continue  # a relative import outside a package cannot run
                base = module.split(".")
                base = base if is_package else base[:-1]
                base = base[: len(base) - (n.level - 1)] if n.level > 1 else base
                name = ".".join(base + ([n.module] if n.module else []))
            else:
                name = n.module or ""
            yield n.lineno, name, [a.name for a in n.names if a.name != "*"]
        elif isinstance(n, ast.Call):
            f = n.func
            dynamic = (isinstance(f, ast.Attribute) and f.attr == "import_module"
                       and isinstance(f.value, ast.Name) and f.value.id == "importlib") or \
                      (isinstance(f, ast.Name) and f.id in ("__import__", "import_module"))
            if dynamic and n.args:
                arg = n.args[0]
                if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
                    yield n.lineno, arg.value, None
                else:
                    yield n.lineno, None, None


def build_graph(root: Path = ROOT, include_tests: bool = False, scanned=SCANNED) -> Graph:
    resolver = Resolver(root)
    graph = Graph()
    for top in scanned:
        for path in sorted((root / top).rglob("*.py")):
            rel = path.relative_to(root)
            if SKIP_DIRS & set(rel.parts) or (not include_tests and resolver.is_test(rel)):
                continue
            graph.files += 1
            src_node = rel.parent.as_posix()
            graph.nodes.add(src_node)
            module = resolver.module_of(rel)
            # a folder outside package-dir may be run as scripts (python bench/run.py), which puts
            # the script's folder on sys.path: its siblings import as top-level names
            script_dir = rel.parent if not resolver.installed(rel) else None
            tree = ast.parse(path.read_text(), filename=str(rel))
            for line, name, aliases in _imports(tree, module, rel.name == "__init__.py"):
                if name is None:
                    graph.dynamic.append((rel.as_posix(), line))
                    continue
                targets = []
                for alias in aliases or []:  # `from pkg import sub`: the submodule if it is one
                    sub = resolver.locate(f"{name}.{alias}", script_dir)
                    if sub is not None:
                        targets.append((f"{name}.{alias}", sub))
                if not targets:  # the module itself (`from pkg import attr`, `import a.b`)
                    found = resolver.locate(name, script_dir)
                    if found is None:
                        if resolver.internal(name):
                            graph.unresolved.append(Import(rel.as_posix(), line, name, None))
                        continue
                    targets.append((name, found))
                for full, located in targets:
                    dst = resolver.node(located)
                    graph.nodes.add(dst)
                    if dst != src_node:
                        graph.edges[(src_node, dst)].append(Import(rel.as_posix(), line, full, dst))
    return graph


def report(graph: Graph, show_files: bool = False) -> str:
    lines = [f"{graph.files} files, {len(graph.nodes)} folders, {len(graph.edges)} folder edges "
             "(imports at any nesting level):"]
    for (a, b), imps in sorted(graph.edges.items()):
        lines.append(f"  {a:<20} -> {b:<20} {len(imps):>3}")
        if show_files:
            lines += [f"      {i.file}:{i.line} {i.name}" for i in imps]
    if graph.unresolved:
        lines.append("internal imports that resolve to no file:")
        lines += [f"  {i.file}:{i.line} {i.name}" for i in graph.unresolved]
    if graph.dynamic:
        lines.append("dynamic imports of a computed name (not in the graph):")
        lines += [f"  {f}:{ln}" for f, ln in graph.dynamic]
    cycles = graph.cycles()
    if not cycles:
        lines.append("no cycles")
    for comp in cycles:
        lines.append(f"CYCLE: {' <-> '.join(comp)}")
        for (a, b), imps in sorted(graph.edges.items()):
            if a in comp and b in comp:
                lines.append(f"  {a} -> {b}:")
                lines += [f"      {i.file}:{i.line} {i.name}" for i in imps]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python tools/import_graph.py", description=__doc__.splitlines()[0])
    p.add_argument("--with-tests", action="store_true", help="also count test modules (passes/*_test.py, ...)")
    p.add_argument("--files", action="store_true", help="list the imports behind every edge")
    p.add_argument("--root", type=Path, default=ROOT, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    graph = build_graph(args.root, include_tests=args.with_tests)
    print(report(graph, show_files=args.files))
    return 1 if graph.cycles() else 0


if __name__ == "__main__":
    sys.exit(main())
