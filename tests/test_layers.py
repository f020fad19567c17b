"""The import graph of every module is a strict DAG of layers, and no module takes another's privates.

Layers, lowest first (a module may import its own layer and the layers below):

0. kernels: ``jaxcloth`` and its ``geometry`` and ``stereo`` packages, readers and writers;
1. ``jaxcloth.policy``: the decisions;
2. ``envs``: the simulation;
3. commands: ``jaxcloth.cli`` (perception commands; it finds the simulation commands through the
   ``jaxcloth.commands`` entry-point group), ``envs.commands``, ``experiments``;
4. ``tests``.

Nothing in the ``jaxcloth`` package imports ``envs`` (the CLI included): the package stands alone.
Imports are read from the source (every ``import`` statement, in functions too), so a lazy import
counts as much as one at the top. A test may take the private names of the modules it names in a
module-level ``TESTS_INTERNALS_OF`` tuple (it tests their internals); nothing else may.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("jaxcloth", "envs", "experiments", "tests")
LAYER_NAMES = ("kernels", "policy", "envs", "commands", "tests")
#: underscore attributes that are public API: namedtuple's and os's
PUBLIC_UNDERSCORE = {"_replace", "_asdict", "_make", "_field_defaults", "_exit"}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def discover() -> dict[str, Path]:
    """Every Python module of the project: ``{dotted name: path}``."""
    return {module_name(path): path for pkg in PACKAGES for path in sorted((ROOT / pkg).rglob("*.py"))}


def layer(mod: str) -> int:
    top = mod.split(".")[0]
    if top == "tests":
        return 4
    if top == "experiments" or mod.startswith(("jaxcloth.cli", "envs.commands")):
        return 3
    if top == "envs":
        return 2
    if mod.startswith("jaxcloth.policy"):
        return 1
    return 0


def is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


class Imports(ast.NodeVisitor):
    """The project modules one module imports (with line numbers) and the private names it takes."""

    def __init__(self, mod: str, path: Path, modules: dict[str, Path]):
        self.mod, self.path, self.modules = mod, path, modules
        self.package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        self.edges: list[tuple[str, int]] = []
        self.private: list[tuple[str, int]] = []  # ("module.name" or ".attr", line)

    def resolve(self, name: str) -> str | None:
        """The project module ``name`` is, or the nearest package of it that is one."""
        parts = name.split(".")
        # scripts in experiments/ and tests/ import their siblings by bare name
        top = self.mod.split(".")[0]
        if top in ("experiments", "tests") and f"{top}.{parts[0]}" in self.modules:
            parts = [top, *parts]
        while parts:
            cand = ".".join(parts)
            if cand in self.modules:
                return cand
            parts.pop()
        return None

    def visit_Import(self, node):
        for alias in node.names:
            target = self.resolve(alias.name)
            if target:
                self.edges.append((target, node.lineno))
            self.check_module_path(alias.name, target, node.lineno)

    def visit_ImportFrom(self, node):
        if node.level:
            base = self.package.split(".")
            base = base[: len(base) - (node.level - 1)]
            source = ".".join(base + ([node.module] if node.module else []))
        else:
            source = node.module or ""
        if source == "__future__":
            return
        for alias in node.names:
            target = self.resolve(f"{source}.{alias.name}") or self.resolve(source)
            if target:
                self.edges.append((target, node.lineno))
            if is_private(alias.name) and f"{source}.{alias.name}" not in self.modules:
                self.private.append((f"{source}.{alias.name}", node.lineno))
        self.check_module_path(source, self.resolve(source), node.lineno)

    def check_module_path(self, name: str, target: str | None, line: int):
        """An underscore module may be imported only from its own package."""
        parts = name.split(".")
        for i, part in enumerate(parts):
            if is_private(part):
                owner = ".".join(parts[:i])
                mine = target is not None and target.rpartition(".")[0] == self.package
                if not mine and not (owner and self.mod.startswith(owner + ".")):
                    self.private.append((name, line))
                return

    def visit_Attribute(self, node):
        if is_private(node.attr) and node.attr not in PUBLIC_UNDERSCORE:
            base = node.value
            if not (isinstance(base, ast.Name) and base.id in ("self", "cls")) and not (
                isinstance(base, ast.Call) and isinstance(base.func, ast.Name) and base.func.id == "super"
            ):
                self.private.append((f".{node.attr}", node.lineno))
        self.generic_visit(node)


def defined_names(tree: ast.AST) -> set[str]:
    """The names a module defines: functions, classes, assignments, attributes set on anything."""
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            out.add(node.name)
        elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
            out.add(node.id)
        elif isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Store):
            out.add(node.attr)
        elif isinstance(node, ast.arg):
            out.add(node.arg)
        elif isinstance(node, ast.alias) and node.asname:
            out.add(node.asname)
    return out


def internals_of(tree: ast.AST) -> tuple[str, ...]:
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(
            isinstance(t, ast.Name) and t.id == "TESTS_INTERNALS_OF" for t in node.targets
        ):
            return tuple(ast.literal_eval(node.value))
    return ()


def analyse(modules: dict[str, Path]):
    """``(edges, private)``: ``{module: [(imported module, line)]}`` and the private names each
    module takes that it may not."""
    trees = {m: ast.parse(p.read_text(), str(p)) for m, p in modules.items()}
    names = {m: defined_names(t) for m, t in trees.items()}
    edges, private = {}, {}
    for mod, tree in trees.items():
        v = Imports(mod, modules[mod], modules)
        v.visit(tree)
        edges[mod] = [(t, line) for t, line in v.edges if t != mod]
        allowed = set(names[mod])
        allowed_modules = {mod}
        for other in internals_of(tree):
            if other not in modules:
                raise ValueError(f"{modules[mod]}: TESTS_INTERNALS_OF names {other!r}, not a module")
            allowed |= names[other]
            allowed_modules.add(other)
        bad = []
        for name, line in v.private:
            if name.startswith("."):
                if name[1:] not in allowed:
                    bad.append((name, line))
            elif name.rpartition(".")[0] not in allowed_modules:
                bad.append((name, line))
        private[mod] = bad
    return edges, private


def upward(edges, modules) -> list[str]:
    out = []
    for mod, targets in edges.items():
        for target, line in targets:
            if layer(target) > layer(mod):
                out.append(f"{modules[mod].relative_to(ROOT)}:{line}: {mod} ({LAYER_NAMES[layer(mod)]}) "
                           f"imports {target} ({LAYER_NAMES[layer(target)]})")  # fmt: skip
            elif mod.split(".")[0] == "jaxcloth" and target.split(".")[0] == "envs":
                out.append(f"{modules[mod].relative_to(ROOT)}:{line}: {mod} imports {target}: the jaxcloth "
                           "package finds the simulation through entry points")  # fmt: skip
    return out


def circles(edges) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm)."""
    graph = {m: sorted({t for t, _ in ts}) for m, ts in edges.items()}
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


@pytest.fixture(scope="module")
def graph():
    modules = discover()
    edges, private = analyse(modules)
    return modules, edges, private


def test_modules_found(graph):
    modules, edges, _ = graph
    for must in ("jaxcloth.geometry.pipeline", "jaxcloth.policy", "envs.episode", "tests.test_layers"):
        assert must in modules
    assert sum(len(v) for v in edges.values()) > 200


def test_no_upward_import(graph):
    modules, edges, _ = graph
    bad = upward(edges, modules)
    assert not bad, "upward imports:\n" + "\n".join(bad)


def test_no_circle(graph):
    _, edges, _ = graph
    found = circles(edges)
    assert not found, "import circles:\n" + "\n".join(" <-> ".join(c) for c in found)


def test_no_private_name_from_another_module(graph):
    modules, _, private = graph
    bad = [f"{modules[m].relative_to(ROOT)}:{line}: {name}" for m, v in private.items() for name, line in v]
    assert not bad, "private names taken from other modules:\n" + "\n".join(sorted(bad))


def test_no_two_modules_share_a_name(graph):
    """In the packages (``jaxcloth``, ``envs``) a module's file name says which one it is."""
    modules, _, _ = graph
    seen: dict[str, str] = {}
    for mod, path in modules.items():
        if mod.split(".")[0] in ("jaxcloth", "envs") and path.name not in ("__init__.py", "__main__.py"):
            assert path.stem not in seen, f"{mod} and {seen[path.stem]} share the name {path.stem}"
            seen[path.stem] = mod
    assert len(seen) > 60


def test_the_checks_catch_what_they_guard(tmp_path):
    """The analysis on a made-up project: an upward import, a circle and a taken private."""
    files = {
        "jaxcloth/__init__.py": "",
        "jaxcloth/geometry/__init__.py": "",
        "jaxcloth/geometry/a.py": "from jaxcloth.geometry import b\n_secret = 1\n",
        "jaxcloth/geometry/b.py": "def f():\n    from jaxcloth.geometry.a import _secret\n",
        "jaxcloth/policy/__init__.py": "",
        "jaxcloth/policy/p.py": "import jaxcloth.geometry.a\n",
        "jaxcloth/geometry/c.py": "import jaxcloth.policy.p\n",
        "envs/__init__.py": "",
        "envs/e.py": "import jaxcloth.policy.p as p\nx = p._hidden\n",
        "jaxcloth/io.py": "import envs.e\n",
    }
    for rel, text in files.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    modules = {".".join(Path(r).with_suffix("").parts).removesuffix(".__init__"): tmp_path / r for r in files}
    edges, private = analyse(modules)
    global ROOT
    saved, ROOT = ROOT, tmp_path
    try:
        up = upward(edges, modules)
    finally:
        ROOT = saved
    assert any("jaxcloth.geometry.c (kernels) imports jaxcloth.policy.p (policy)" in u for u in up)
    assert any("jaxcloth.io" in u and "envs.e" in u for u in up)
    assert len(up) == 2
    assert circles(edges) == [["jaxcloth.geometry.a", "jaxcloth.geometry.b"]]
    assert private["jaxcloth.geometry.b"] == [("jaxcloth.geometry.a._secret", 2)]
    assert private["envs.e"] == [("._hidden", 2)]
    assert not private["jaxcloth.geometry.a"]
