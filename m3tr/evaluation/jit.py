"""Numba kernels compiled on first call, with numba itself imported only then.

Importing numba costs about 0.3 s of CPU, more than the rest of ``m3tr evaluate``'s
start-up; a command that stops at ``--help`` or at an input error should not pay it.
:func:`lazy_njit` is ``numba.njit`` with the import and the dispatcher creation deferred
to the first call; the on-disk cache (``cache=True``) works as for ``numba.njit`` (it is
keyed by the kernel's source file and name). A lazy kernel is called from Python only:
numba cannot call it from inside another compiled function.
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Callable
from typing import Any

#: Every kernel defined so far (for :func:`load_cached`).
KERNELS: list[LazyKernel] = []


class LazyKernel:
    """A function compiled with ``numba.njit(**options)`` when it is first called."""

    def __init__(self, func: Callable, options: dict[str, Any]) -> None:
        KERNELS.append(self)
        self.py_func = func
        self._options = options
        self._dispatcher: Callable | None = None
        self._lock = threading.Lock()
        functools.update_wrapper(self, func)

    @property
    def dispatcher(self) -> Callable:
        """The numba dispatcher (imports numba and creates it on first access)."""
        if self._dispatcher is None:
            with self._lock:
                if self._dispatcher is None:
                    import numba

                    self._dispatcher = numba.njit(**self._options)(self.py_func)
        return self._dispatcher

    def __call__(self, *args: Any) -> Any:
        return self.dispatcher(*args)


def lazy_njit(**options: Any) -> Callable[[Callable], LazyKernel]:
    """Decorator: ``numba.njit(**options)``, deferred to the first call (see the module)."""

    def wrap(func: Callable) -> LazyKernel:
        return LazyKernel(func, options)

    return wrap


def load_cached() -> int:
    """Load every compiled version of every kernel that numba's on-disk cache holds; return how
    many. The warm stage server (:mod:`m3tr.warm`) calls it when it starts and after each
    stage it forks (a fresh clone's first evaluation compiles and caches them), so that the
    stages it forks find them loaded (about 0.5 s of every evaluation's start-up); a version
    already loaded costs a dictionary lookup. Reads numba's cache index,
    a private structure: a kernel whose index cannot be read is simply left to its first call.
    """
    loaded = 0
    for kernel in KERNELS:
        try:
            dispatcher = kernel.dispatcher
            index = dispatcher._cache._cache_file._load_index()
            for key in index:
                dispatcher.compile(key[0])
                loaded += 1
        except Exception:  # best effort: the first call compiles or loads it
            continue
    return loaded
