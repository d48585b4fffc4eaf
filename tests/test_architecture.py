"""The package's imports run one way, down the layers of the data flow, and cross no private names.

The layers, lowest first (docs/architecture.md): a module may import from its own layer
or from a lower one, never from a higher one. The test parses every import statement of the
package, at module level and inside functions (lazy imports count), so a new module must be given
a layer here before it can land.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "risk_control"

# A layer is a subpackage (or, for the foundations and the entry points, top-level modules):
# every module inside ``simulation/`` is in the simulation layer, and so on.
LAYERS: dict[str, tuple[str, ...]] = {
    "foundations": ("checks", "errors", "feedback", "policy", "systems"),
    "simulation": ("simulation",),
    "engines": ("engines",),
    "risk": ("risk",),
    "algorithms": ("algorithms",),
    "evaluation": ("evaluation",),
    "figures": ("figures",),
    "io": ("io",),
    "config": ("config",),
    "training": ("training",),
    "study": ("study",),
    "cli": ("cli",),
    "entry points": ("__main__", ""),  # "": the package's __init__ (lazy re-exports)
}
_HOME = {home: rank for rank, homes in enumerate(LAYERS.values()) for home in homes}


def _module_name(path: Path, root: Path = PACKAGE) -> str:
    parts = path.relative_to(root).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _ranks(root: Path) -> dict[str, int]:
    """Each module of the package under ``root`` -> the rank of its layer; unlayered ones are left out."""
    names = [_module_name(p, root) for p in sorted(root.rglob("*.py")) if "__pycache__" not in p.parts]
    return {m: r for m in names if (r := _HOME.get(m, _HOME.get(m.split(".")[0]))) is not None}


MODULES = [p for p in sorted(PACKAGE.rglob("*.py")) if "__pycache__" not in p.parts]
RANK = _ranks(PACKAGE)


def _imports(path: Path, root: Path) -> list[tuple[int, str, list[str]]]:
    """(line, imported module relative to the package, the names taken from it) per import."""
    module = _module_name(path, root).split(".")
    here = module if path.name == "__init__.py" else module[:-1]  # the package a relative import starts in
    out = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = here[:len(here) - node.level + 1]
                target = ".".join([p for p in base if p] + ([node.module] if node.module else []))
            elif node.module and node.module.split(".")[0] == "risk_control":
                target = node.module.partition(".")[2]
            else:
                continue
            names = [a.name for a in node.names]
            # "from . import reference" imports a module; "from .sde import simulate" a name of one
            submodules = [n for n in names if ".".join(filter(None, (target, n))) in RANK]
            out += [(node.lineno, ".".join(filter(None, (target, n))), []) for n in submodules]
            rest = [n for n in names if n not in submodules]
            if rest or not submodules:
                out.append((node.lineno, target, rest))
        elif isinstance(node, ast.Import):
            out += [(node.lineno, a.name.partition(".")[2], []) for a in node.names
                    if a.name.split(".")[0] == "risk_control"]
    return out


def _private_attributes(path: Path, root: Path) -> list[str]:
    """``alias._x`` where ``alias`` names a package module this file imported (``from . import sde``)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    module = _module_name(path, root).split(".")
    here = module if path.name == "__init__.py" else module[:-1]
    aliases = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and (node.level or (node.module or "").split(".")[0] == "risk_control"):
            base = ".".join(here[:len(here) - node.level + 1]) if node.level else ""
            target = ".".join(filter(None, (base,
                                             node.module if node.level else (node.module or "").partition(".")[2])))
            for a in node.names:
                if ".".join(filter(None, (target, a.name))) in RANK:
                    aliases[a.asname or a.name] = ".".join(filter(None, (target, a.name)))
    return [f"{path.name}:{node.lineno} takes the private {aliases[node.value.id]}.{node.attr}"
            for node in ast.walk(tree)
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases
            and node.attr.startswith("_") and not (node.attr.startswith("__") and node.attr.endswith("__"))]


def _layer(module: str) -> str:
    return list(LAYERS)[RANK[module]]


def violations(path: Path, root: Path = PACKAGE) -> list[str]:
    """One line per import of ``path`` that goes up a layer, names no layered module, or takes a
    private name (``_x``; dunders such as ``__version__`` are public, and the package root's
    dunders may be imported from any layer)."""
    module, out = _module_name(path, root), []
    for line, target, names in _imports(path, root):
        where = f"{path.name}:{line}"
        if target not in RANK:
            out.append(f"{where} imports risk_control.{target}, which has no layer")
        elif target == "" and names and all(n.startswith("__") for n in names):
            pass  # the package root's own facts (__version__) are importable from anywhere
        elif RANK[target] > RANK[module]:
            out.append(f"{where} imports {target or 'risk_control'} ({_layer(target)}) from layer {_layer(module)}")
        out += [f"{where} takes the private {target}.{n}" for n in names
                if n.startswith("_") and not (n.startswith("__") and n.endswith("__"))]
    return out + _private_attributes(path, root)




def test_every_module_has_a_layer():
    missing = [_module_name(p) for p in MODULES if _module_name(p) not in RANK]
    assert not missing, f"give these modules a layer in tests/test_architecture.py: {missing}"


@pytest.mark.parametrize("path", MODULES, ids=lambda p: _module_name(p) or "__init__")
def test_imports_run_down_the_layers_and_take_no_private_name(path):
    assert violations(path) == []


@pytest.mark.parametrize("planted, expected", [
    ("from .training.loop import train", "imports training.loop (training) from layer foundations"),
    ("from .engines import ENGINES", "imports engines (engines) from layer foundations"),
    ("from .checks import _private", "takes the private checks._private"),
    ("from risk_control.study import reproduce", "imports study.reproduce (study) from layer foundations"),
    ("import risk_control.sde", "imports risk_control.sde, which has no layer"),  # an old, moved name
    ("import risk_control.cli.commands", "imports cli.commands (cli) from layer foundations"),
    ("import risk_control.app.training", "imports risk_control.app.training, which has no layer"),
    ("from .nowhere import x", "imports risk_control.nowhere, which has no layer"),
    ("from . import checks as c; c._private", "takes the private checks._private"),
])
def test_the_checker_finds_a_planted_violation(tmp_path, planted, expected):
    """The parser is not vacuous: each kind of bad import, planted in a copy of policy.py
    inside a function (a lazy import), is reported; the unplanted copy is clean."""
    root = tmp_path / "risk_control"
    root.mkdir()
    source = (PACKAGE / "policy.py").read_text()
    (root / "policy.py").write_text(source)
    assert violations(root / "policy.py", root) == []
    (root / "policy.py").write_text(source + f"\n\ndef _lazy():\n    {planted}\n")
    (found,) = violations(root / "policy.py", root)
    assert expected in found


MAX_LINES = 400  # a module a newcomer reads in one sitting; a longer one is split by concern


def test_no_module_is_longer_than_400_lines():
    """Every module of the package has at most MAX_LINES lines (the offenders are named)."""
    long = {_module_name(p) or "__init__": n for p in MODULES if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not long, f"modules over {MAX_LINES} lines: {long}; split them by concern"
