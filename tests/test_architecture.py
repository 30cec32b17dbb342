"""The package layout of DESIGN.md section 1 and STYLE.md, checked by parsing msjax/**/*.py.

Pure `ast` on the sources: nothing of msjax is imported, so this runs in well under a second.

- every module has at most `MAX_LINES` lines;
- no module imports from a higher floor (DESIGN.md section 1, lowest first), counting every
  import anywhere in the module (a lazy import inside a function is still a dependency);
- no module imports another module's private (underscore) name, nor a private module of another
  package.

Debt that exists today is listed, one entry with its reason each, in `KNOWN_VIOLATIONS`: the test
fails on any violation not listed there, and on a listed one that is gone (delete its entry).
"""

from __future__ import annotations

import ast
import functools
from collections.abc import Iterable
from pathlib import Path
from typing import NamedTuple

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "msjax"
MAX_LINES = 500

# Floors, lowest first (DESIGN.md section 1). Keys are module names or package prefixes; the
# longest matching key wins, so a module can sit above the rest of its package.
FLOORS: dict[str, int] = {
    "msjax.errors": 0,
    "msjax.version": 0,
    "msjax.status": 0,
    "msjax.files": 0,
    "msjax.geometry": 0,
    "msjax.kinematics": 1,
    "msjax.filters": 2,
    "msjax.ba": 2,
    "msjax.nets": 2,  # the networks only: layers, models, losses
    "msjax.eval": 2,  # metrics: ate_rpe, drift, consistency, association, metrics
    "msjax.data": 3,
    "msjax.vision": 4,
    "msjax.vio": 5,
    "msjax.studies": 6,
    "msjax.nets.data": 6,  # network training data (imports msjax.data, vision and vio)
    "msjax.nets.train": 6,  # the training loop (imports nets.data)
    "msjax.nets.recipes": 6,  # the model modules' fit recipes (import nets.train)
    "msjax.nets.registry": 6,  # the training recipes (imports nets.data and nets.train)
    "msjax.eval.plots": 6,  # plots sit at the top with the reports
    "msjax.cli": 7,
    "msjax": 7,  # msjax/__init__.py
    "msjax.__main__": 7,
}

FLOOR_NAMES = {
    0: "0 (errors, version, status, files, geometry)",
    1: "1 (kinematics)",
    2: "2 (filters, ba, nets models, eval metrics)",
    3: "3 (data)",
    4: "4 (vision)",
    5: "5 (vio)",
    6: "6 (studies, nets training, eval.plots)",
    7: "7 (cli, msjax/__init__, __main__)",
}

# Known debt: (module path, imported module, imported name or "" for a plain `import`) -> reason.
# Keep one line of reason per entry; remove an entry when its import is fixed.
KNOWN_VIOLATIONS: dict[tuple[str, str, str], str] = {
    # --- upward imports ---
    # --- private names ---
}


class Source(NamedTuple):
    """One parsed module: its repository-relative path, dotted name and syntax tree."""

    path: str
    name: str
    is_package: bool
    lines: int
    tree: ast.Module


class Import(NamedTuple):
    """One imported msjax name: the module it resolves to and the name as written."""

    line: int
    module: str  # the msjax module depended on (a submodule when `name` is one)
    source: str  # the module written after `from` (or after `import`)
    name: str  # the imported name ("" never: a plain `import msjax.x` gives its last part)


def _sources() -> list[Source]:
    out = []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(ROOT)
        parts = list(rel.with_suffix("").parts)
        is_package = parts[-1] == "__init__"
        if is_package:
            parts.pop()
        text = path.read_text(encoding="utf-8")
        tree = ast.parse(text, filename=str(rel))
        lines = len(text.splitlines())
        out.append(Source(rel.as_posix(), ".".join(parts), is_package, lines, tree))
    return out


SOURCES = _sources()
MODULES = frozenset(s.name for s in SOURCES)


def floor_of(module: str) -> int | None:
    """The floor of a dotted module name: its longest prefix in FLOORS."""
    parts = module.split(".")
    for i in range(len(parts), 0, -1):
        key = ".".join(parts[:i])
        if key in FLOORS:
            return FLOORS[key]
    return None


def _package_of(src: Source) -> str:
    return src.name if src.is_package else src.name.rpartition(".")[0]


@functools.cache
def _imports(src: Source) -> list[Import]:
    """Every msjax import in a module, at any depth (lazy imports included)."""
    out = []
    for node in ast.walk(src.tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name == "msjax" or alias.name.startswith("msjax."):
                    last = alias.name.rpartition(".")[2]
                    out.append(Import(node.lineno, alias.name, alias.name, last))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = _package_of(src).split(".")
                base = base[: len(base) - (node.level - 1)]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module or ""
            if source != "msjax" and not source.startswith("msjax."):
                continue
            for alias in node.names:
                sub = f"{source}.{alias.name}"
                module = sub if sub in MODULES else source
                out.append(Import(node.lineno, module, source, alias.name))
    return out


def _is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _floor_violations(src: Source) -> list[tuple[tuple[str, str, str], str]]:
    own = floor_of(src.name)
    own_package = _package_of(src)
    out = []
    for imp in _imports(src):
        target = floor_of(imp.module)
        if own is None or target is None or target <= own:
            continue
        if src.is_package and imp.module.startswith(own_package + "."):
            continue  # a package's __init__ may re-export its own modules
        out.append(
            (
                (src.path, imp.module, imp.name),
                f"{src.path}:{imp.line}: imports {imp.name!r} from {imp.source} ({imp.module}, "
                f"floor {FLOOR_NAMES[target]}) from floor {FLOOR_NAMES[own]}",
            )
        )
    return out


def _private_violations(src: Source) -> list[tuple[tuple[str, str, str], str]]:
    own_package = _package_of(src)
    out = []
    for imp in _imports(src):
        if imp.module == src.name:
            continue
        why = None
        if _is_private(imp.name):
            why = f"the private name {imp.name!r}"
        else:
            # A private module (e.g. msjax.geometry._helpers) is for its own package only.
            parts = imp.module.split(".")
            for i, part in enumerate(parts):
                owner = ".".join(parts[:i])
                if _is_private(part) and not (
                    own_package == owner or own_package.startswith(owner + ".")
                ):
                    why = f"{imp.name!r} from the private module {'.'.join(parts[: i + 1])!r}"
                    break
        if why is not None:
            message = f"{src.path}:{imp.line}: imports {why} ({imp.module})"
            out.append(((src.path, imp.module, imp.name), message))
    return out


def _lines(items: Iterable[str]) -> str:
    return "".join(f"\n  {item}" for item in items)


def _check(kind: str, found: list[tuple[tuple[str, str, str], str]]) -> None:
    new = [message for key, message in found if key not in KNOWN_VIOLATIONS]
    assert not new, (
        f"{len(new)} {kind} (DESIGN.md section 1, STYLE.md 'Layout'); fix them, or, for debt "
        "agreed on, list them in tests/test_architecture.py KNOWN_VIOLATIONS:" + _lines(new)
    )


def test_every_module_has_a_floor() -> None:
    missing = [s.path for s in SOURCES if floor_of(s.name) is None]
    assert not missing, "modules without a floor in tests/test_architecture.py FLOORS:" + _lines(
        missing
    )


def test_module_length() -> None:
    long = [f"{s.path}: {s.lines} lines" for s in SOURCES if s.lines > MAX_LINES]
    assert not long, f"modules over {MAX_LINES} lines (STYLE.md: split along a seam):" + _lines(
        long
    )


def test_no_upward_imports() -> None:
    found = [v for s in SOURCES for v in _floor_violations(s)]
    _check("upward imports", found)


def test_no_private_imports() -> None:
    found = [v for s in SOURCES for v in _private_violations(s)]
    _check("imports of private names", found)


def test_known_violations_are_current() -> None:
    found = {key for s in SOURCES for key, _ in _floor_violations(s) + _private_violations(s)}
    stale = sorted(set(KNOWN_VIOLATIONS) - found)
    assert not stale, "KNOWN_VIOLATIONS entries that no longer occur; delete them:" + _lines(
        map(str, stale)
    )


def test_the_checks_can_fail() -> None:
    """The scanner sees lazy, aliased and relative imports, and private names."""
    code = (
        "import msjax.vio.pipeline as p\n"
        "def f():\n"
        "    from msjax import cli\n"
        "    from msjax.vio.frames import _foo\n"
        "from . import so3\n"
        "from msjax.geometry._helpers import as_float\n"
    )
    src = Source("msjax/geometry/fake.py", "msjax.geometry.fake", False, 5, ast.parse(code))
    upward = {key[1] for key, _ in _floor_violations(src)}
    assert upward == {"msjax.vio.pipeline", "msjax.cli", "msjax.vio.frames"}
    private = [key for key, _ in _private_violations(src)]
    assert private == [("msjax/geometry/fake.py", "msjax.vio.frames", "_foo")]
    outside = src._replace(path="msjax/filters/fake.py", name="msjax.filters.fake")
    private = [key for key, _ in _private_violations(outside)]
    assert ("msjax/filters/fake.py", "msjax.geometry._helpers", "as_float") in private
