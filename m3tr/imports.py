"""Which m3tr modules a stage script runs, read from the source with ``ast`` (nothing is
imported), and the code manifest of a script: those files and their MD5.

The ``code`` stage writes one manifest per script (``reports/code/<script>.json``); every
other stage depends on its script's manifest instead of listing each module it imports.
A manifest changes exactly when the script or one of those modules does, so a stage
re-runs when its code changes and only then, while ``dvc.lock`` holds one entry for the
code of a stage instead of one per module (DVC rewrites the whole lock after every stage).

Every ``import`` / ``from ... import`` of a module counts, also inside functions (a lazy
import runs when its function does), except those under ``if TYPE_CHECKING:``. Importing
``m3tr.a.b`` also runs the ``__init__.py`` of ``m3tr`` and ``m3tr.a``; those count where
they hold code (a docstring alone cannot change what a stage computes). A module named by
a string (``importlib.import_module("m3tr...")``) is not an import of the script.
"""

from __future__ import annotations

import ast
import hashlib
from functools import cache
from pathlib import Path

from m3tr.errors import InputError

PACKAGE = "m3tr"
#: The folder that holds the ``m3tr`` package (the repository).
ROOT = Path(__file__).resolve().parents[1]


def module_file(module: str, root: Path = ROOT) -> Path | None:
    """The file of a project module (``m3tr.a.b`` -> ``m3tr/a/b.py`` or ``m3tr/a/b/__init__.py``)."""
    base = root.joinpath(*module.split("."))
    for path in (base.with_suffix(".py"), base / "__init__.py"):
        if path.is_file():
            return path
    return None


def module_name(path: Path, root: Path = ROOT) -> str:
    """The dotted name of a project file (``m3tr/a/b.py`` or ``m3tr/a/b/__init__.py`` -> ``m3tr.a.b``)."""
    rel = path.resolve().relative_to(root).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


@cache
def _has_code(init: Path) -> bool:
    body = ast.parse(init.read_text()).body
    return any(not (isinstance(n, ast.Expr) and isinstance(n.value, ast.Constant)) for n in body)


def _type_checking_nodes(tree: ast.AST) -> set[int]:
    skip = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            skip.update(id(n) for stmt in node.body for n in ast.walk(stmt))
    return skip


def direct_imports(path: Path, root: Path = ROOT) -> set[str]:
    """The project modules ``path`` imports (dotted names, each one a file of the project)."""
    try:
        tree = ast.parse(path.read_text(), filename=str(path))
    except SyntaxError as err:
        raise InputError(f"{path}:{err.lineno}: not valid Python: {err.msg}") from err
    skip = _type_checking_nodes(tree)
    here = module_name(path, root) if path.resolve().is_relative_to(root / PACKAGE) else ""
    names: set[str] = set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: from the module's own package
                package = here.split(".")[: len(here.split(".")) - node.level + (path.name == "__init__.py")]
                base = ".".join(package + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            names.add(base)
            names.update(f"{base}.{alias.name}" for alias in node.names)  # `from pkg import module`
    out = set()
    for name in names:
        if name.split(".")[0] != PACKAGE:
            continue
        parts = name.split(".")
        for i in range(1, len(parts) + 1):  # the module and the packages it runs on the way
            file = module_file(".".join(parts[:i]), root)
            if file is not None and (file.name != "__init__.py" or _has_code(file)):
                out.add(".".join(parts[:i]))
    return {m for m in out if m != here}


def closure(path: Path, root: Path = ROOT) -> set[str]:
    """Every project module that running ``path`` may import, transitively."""
    seen: set[str] = set()
    todo = list(direct_imports(path, root))
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        file = module_file(name, root)
        if file.name == "__init__.py" and not _has_code(file):
            continue
        todo.extend(direct_imports(file, root) - seen)
    return seen


def manifest(script: Path, root: Path = ROOT) -> dict[str, str]:
    """``{path: md5}`` of the script and of every module it runs (paths relative to ``root``, sorted)."""
    files = [script.resolve()] + [module_file(m, root) for m in closure(script, root)]
    out = {str(f.relative_to(root)): hashlib.md5(f.read_bytes()).hexdigest() for f in files}
    return dict(sorted(out.items()))
