"""The package's architecture, checked by walking the AST of every module of ``icmplan/``.

* Imports go down the layers of :data:`LAYERS` (a module may import from its own layer or a
  lower one), every module has a layer, and the imports have no cycle.
* No module uses another module's private names: no ``from icmplan.x import _name``, no
  ``module._name`` on an imported icmplan module, and no ``obj._name`` on anything but
  ``self``/``cls`` (see "Limits" below).

What counts as an import: every ``import``/``from … import`` anywhere in the module (top level,
inside functions, under ``if TYPE_CHECKING``: a type needed from a higher layer means the type
sits in the wrong place, and an import deferred to break a cycle is still the cycle), and every
string constant that is exactly the dotted name of an icmplan module (what
``importlib.import_module`` is given). Importing ``icmplan.p.q`` from outside the subpackage
``icmplan.p`` also imports ``icmplan.p`` (its ``__init__`` runs first).

The bare package ``icmplan`` (its ``__init__``, the user's facade) is the top layer; inside the
package it may be imported only for ``icmplan.__version__`` (the package's own attribute), and
``from icmplan import x`` counts as importing the submodule ``icmplan.x``.

Limits of the check (static, so by construction incomplete): an import built at run time from
pieces of strings is not seen; ``obj._name`` is flagged on any object but ``self``/``cls``,
including another instance of the module's own class (list such a use in
:data:`PRIVATE_ALLOWED` with the reason); a private name reached through ``getattr(obj,
"_name")`` or through a public alias is not seen.

To add a module: put its name in the right layer of :data:`LAYERS` (an entry ``"planner"``
covers ``icmplan.planner`` and every ``icmplan.planner.*`` submodule).
"""

from __future__ import annotations

import ast
from dataclasses import dataclass, field
from pathlib import Path

import pytest

PACKAGE = "icmplan"
ROOT = Path(__file__).resolve().parent.parent / PACKAGE

#: The layers, lowest first: (layer name, modules). A module may import from its own layer and
#: the layers below it, never from one above. An entry covers a module and its submodules.
LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("errors", ("errors",)),
    (
        "values",
        (
            "platform",
            "state",
            "kinematics",
            "checks",
            "fileio",
            "limits",
            "exact",
            "bounds",
            "bag",
            "bag_messages",
            "urdf",
        ),
    ),
    ("data", ("scenario", "runfile")),
    ("optimiser and smoother", ("ocp", "smoothing")),
    ("controllers", ("controllers",)),
    ("simulation and planning", ("sim", "planner")),
    ("reports and adapters", ("report", "plots", "bench", "sweep")),
    ("command line", ("cli",)),
)

#: Known violations in modules other helpers are rewriting (issue 14.2, 14.4): module ->
#: reason. Their checks are expected to fail (xfail, not strict: they pass once fixed).
KNOWN_VIOLATIONS: dict[str, str] = {}

#: Accesses ``obj._name`` that are legitimate (e.g. another instance of the module's own
#: class): (module, source text of the attribute expression) -> reason.
PRIVATE_ALLOWED: dict[tuple[str, str], str] = {}


# --------------------------------------------------------------------------- reading the code
@dataclass
class Module:
    name: str
    path: Path
    is_package: bool
    tree: ast.Module
    imports: dict[str, int] = field(default_factory=dict)  # module -> first line
    private: list[tuple[int, str]] = field(default_factory=list)  # (line, what)


def _module_name(path: Path) -> tuple[str, bool]:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    if parts[-1] == "__init__":
        return ".".join(parts[:-1]), True
    return ".".join(parts), False


def _all_paths() -> list[Path]:
    return sorted(ROOT.rglob("*.py"))


MODULE_NAMES = frozenset(_module_name(p)[0] for p in _all_paths())


def _resolve_from(mod: Module, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module or ""
    base = mod.name.split(".")
    if not mod.is_package:
        base = base[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join([*base, node.module] if node.module else base)


def _is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _read(path: Path, source: str | None = None, name: str | None = None) -> Module:
    """Imports and private-name uses of the module at ``path`` (or of ``source`` as ``name``)."""
    own_name, is_package = _module_name(path)
    name = name or own_name
    if source is None:
        source = path.read_text(encoding="utf-8")
    mod = Module(name, path, is_package, ast.parse(source, str(path)))
    aliases: dict[str, str] = {}  # local name -> icmplan module it is bound to
    package_uses_ok = True

    def add(target: str, line: int) -> None:
        if target != mod.name:
            mod.imports.setdefault(target, line)

    for node in ast.walk(mod.tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name == PACKAGE or a.name.startswith(PACKAGE + "."):
                    if a.asname:
                        aliases[a.asname] = a.name
                    elif a.name == PACKAGE:
                        aliases[PACKAGE] = PACKAGE
                    add(a.name, node.lineno)
        elif isinstance(node, ast.ImportFrom):
            source = _resolve_from(mod, node)
            if source != PACKAGE and not source.startswith(PACKAGE + "."):
                continue
            for a in node.names:
                sub = f"{source}.{a.name}"
                if sub in MODULE_NAMES:
                    aliases[a.asname or a.name] = sub
                    add(sub, node.lineno)
                    continue
                if _is_private(a.name):
                    mod.private.append((node.lineno, f"from {source} import {a.name}"))
                if source == PACKAGE and a.name != "__version__" and mod.name != PACKAGE:
                    mod.private.append(
                        (node.lineno, f"from icmplan import {a.name}: import it from its module")
                    )
                if source != PACKAGE:
                    add(source, node.lineno)
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            if node.value in MODULE_NAMES and node.value != PACKAGE:
                add(node.value, node.lineno)

    for node in ast.walk(mod.tree):
        if not isinstance(node, ast.Attribute):
            continue
        v = node.value
        if isinstance(v, ast.Name) and aliases.get(v.id) == PACKAGE and node.attr != "__version__":
            package_uses_ok = False
        if not _is_private(node.attr):
            continue
        if isinstance(v, ast.Name) and v.id in ("self", "cls"):
            continue
        if isinstance(v, ast.Call) and isinstance(v.func, ast.Name) and v.func.id == "super":
            continue
        text = ast.unparse(node)
        if (mod.name, text) in PRIVATE_ALLOWED:
            continue
        if isinstance(v, ast.Name) and v.id in aliases:
            mod.private.append((node.lineno, f"{text}: private name of module {aliases[v.id]}"))
        else:
            mod.private.append((node.lineno, f"{text}: private attribute of another object"))

    # The facade may be imported for icmplan.__version__ only; then it is no dependency.
    if PACKAGE in mod.imports and mod.name != PACKAGE and package_uses_ok:
        del mod.imports[PACKAGE]
    # Importing icmplan.p.q from outside icmplan.p runs icmplan.p's __init__ too.
    for target in list(mod.imports):
        parts = target.split(".")
        for k in range(2, len(parts)):
            parent = ".".join(parts[:k])
            if parent in MODULE_NAMES and not (mod.name + ".").startswith(parent + "."):
                mod.imports.setdefault(parent, mod.imports[target])
    return mod


MODULES = {m.name: m for m in map(_read, _all_paths())}


def layer_of(module: str) -> int | None:
    """Index in :data:`LAYERS` of a module; the facade ``icmplan`` is above them all."""
    if module == PACKAGE:
        return len(LAYERS)
    rel = module.removeprefix(PACKAGE + ".")
    best: tuple[int, int] | None = None  # (entry length, layer): the longest entry wins
    for i, (_, entries) in enumerate(LAYERS):
        for e in entries:
            if rel == e or rel.startswith(e + "."):
                if best is None or len(e) > best[0]:
                    best = (len(e), i)
    return None if best is None else best[1]


def _layer_name(i: int) -> str:
    return "the package facade" if i == len(LAYERS) else f"layer {i} ({LAYERS[i][0]})"


def _params(check: str) -> list[object]:
    out: list[object] = []
    for name in sorted(MODULES):
        marks = []
        if name in KNOWN_VIOLATIONS and check == "private":
            marks.append(pytest.mark.xfail(reason=KNOWN_VIOLATIONS[name], strict=False))
        out.append(pytest.param(name, marks=marks, id=name))
    return out


def upward_imports(mod: Module) -> list[str]:
    """The imports of ``mod`` from a higher layer or from a module in no layer."""
    mine = layer_of(mod.name)
    assert mine is not None
    upward = []
    for target, line in sorted(mod.imports.items()):
        theirs = layer_of(target)
        if theirs is None or theirs > mine:
            where = "no layer" if theirs is None else _layer_name(theirs)
            upward.append(f"{mod.path.name}:{line} imports {target} ({where})")
    return upward


def find_cycles(graph: dict[str, list[str]]) -> list[str]:
    """Each back edge of a depth-first search of ``graph``, as the cycle it closes."""
    state: dict[str, int] = {}  # 1: on the stack, 2: done
    stack: list[str] = []
    cycles: list[str] = []

    def visit(n: str) -> None:
        state[n] = 1
        stack.append(n)
        for t in graph.get(n, []):
            if state.get(t) == 1:
                cycles.append(" -> ".join([*stack[stack.index(t) :], t]))
            elif t not in state:
                visit(t)
        stack.pop()
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n)
    return cycles


# --------------------------------------------------------------------------- the checks
@pytest.mark.parametrize("name", _params("layer"))
def test_every_module_has_a_layer(name: str) -> None:
    assert layer_of(name) is not None, (
        f"{name} is in no layer: add it to LAYERS in tests/test_layers.py, in the lowest layer "
        "above everything it imports"
    )


@pytest.mark.parametrize("name", _params("imports"))
def test_imports_go_down_the_layers(name: str) -> None:
    mine = layer_of(name)
    if mine is None:
        pytest.skip("no layer (test_every_module_has_a_layer fails)")
    upward = upward_imports(MODULES[name])
    assert not upward, f"{name} is in {_layer_name(mine)} but: " + "; ".join(upward)


def test_imports_have_no_cycle() -> None:
    graph = {n: [t for t in m.imports if t in MODULES] for n, m in MODULES.items()}
    cycles = find_cycles(graph)
    assert not cycles, "import cycles: " + "; ".join(cycles)


@pytest.mark.parametrize("name", _params("private"))
def test_no_private_names_of_other_modules(name: str) -> None:
    found = [f"{MODULES[name].path.name}:{line}: {what}" for line, what in MODULES[name].private]
    assert not found, f"{name} uses private names it does not own: " + "; ".join(found)


# --------------------------------------------------------------------------- the checker itself
def _fake(source: str, name: str = "icmplan.kinematics") -> Module:
    """The reader run on ``source`` as if it were module ``name``."""
    return _read(ROOT / "kinematics.py", source, name)


def test_the_checker_sees_upward_lazy_and_private_uses() -> None:
    src = (
        "import importlib\n"
        "from icmplan import sim\n"
        "from icmplan.runfile import _dumps\n"
        "def f(ocp):\n"
        "    from icmplan.controllers.pid import PIDController\n"
        "    importlib.import_module('icmplan.planner')\n"
        "    return sim._FEASIBLE_RTOL, ocp._i_rho, PIDController\n"
    )
    m = _fake(src)
    assert {"icmplan.sim", "icmplan.runfile", "icmplan.controllers.pid"} <= set(m.imports)
    assert "icmplan.planner" in m.imports and "icmplan.controllers" in m.imports
    whats = " ".join(w for _, w in m.private)
    assert "_dumps" in whats and "sim._FEASIBLE_RTOL" in whats and "ocp._i_rho" in whats
    upward = " ".join(upward_imports(m))
    assert "icmplan.sim" in upward and "icmplan.planner" in upward
    assert "icmplan.runfile" in upward  # data sits above the kinematics' layer


def test_the_checker_allows_own_privates_and_the_version() -> None:
    src = (
        "import icmplan\n"
        "class A:\n"
        "    def f(self):\n"
        "        return self._x, super()._y, icmplan.__version__\n"
    )
    m = _fake(src, "icmplan.sim")
    assert m.private == [] and PACKAGE not in m.imports
    m = _fake("import icmplan\nx = icmplan.simulate\n", "icmplan.sim")
    assert PACKAGE in m.imports


def test_the_cycle_finder_finds_cycles() -> None:
    assert find_cycles({"a": ["b"], "b": ["c"], "c": []}) == []
    assert find_cycles({"a": ["b"], "b": ["c"], "c": ["a"]}) == ["a -> b -> c -> a"]


def test_a_new_module_needs_a_layer() -> None:
    assert layer_of("icmplan.somethingnew") is None
    assert layer_of("icmplan.planner.profiles") == layer_of("icmplan.planner")
    assert layer_of("icmplan.controllers.base") == layer_of("icmplan.controllers")
