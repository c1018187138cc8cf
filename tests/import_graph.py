"""The project's import graph for the tests, read from the source with ``ast`` (nothing is
imported): :mod:`m3tr.imports`, the reader the ``code`` stage writes its manifests with, on
this repository, with each file's direct imports cached for the test session.

Every ``import`` / ``from ... import`` of a module counts, also inside functions (a lazy
import runs when its function does), except those under ``if TYPE_CHECKING:``. Importing
``m3tr.a.b`` also runs the ``__init__.py`` of ``m3tr`` and ``m3tr.a``; those count where they
hold code (a docstring alone cannot change what a stage computes).
"""

from __future__ import annotations

from functools import cache
from pathlib import Path

from m3tr import imports

REPO = Path(__file__).resolve().parents[1]
PACKAGE = imports.PACKAGE


def module_file(module: str) -> Path | None:
    """The file of a project module (``m3tr.a.b`` -> ``m3tr/a/b.py`` or ``m3tr/a/b/__init__.py``)."""
    return imports.module_file(module, REPO)


def module_name(path: Path) -> str:
    return imports.module_name(path, REPO)


@cache
def direct_imports(path: Path) -> frozenset[str]:
    """The project modules ``path`` imports (dotted names, each one a file of the project)."""
    return frozenset(imports.direct_imports(path, REPO))


def closure(path: Path) -> set[str]:
    """Every project module that running ``path`` may import, transitively."""
    return imports.closure(path, REPO)


def project_modules() -> list[Path]:
    return sorted((REPO / PACKAGE).rglob("*.py"))
