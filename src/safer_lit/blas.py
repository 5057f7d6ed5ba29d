"""BLAS threads for the small arrays of the E-step: one, whatever the caller's environment says.

The dual solve of Eq. (6) (:func:`safer_lit.estep.solve_dual`) runs matrix-vector products
and rank-1 updates on (N, K) arrays of a few hundred kilobytes. A multi-threaded OpenBLAS
splits each one across its pool and spins between calls, which on a machine whose cores are
busy costs ten times the work (``BENCHMARKS.md``). ``make``, the notebooks and the training
entry points set one thread (:func:`safer_lit.runs.single_threaded`); a user who calls the
library from their own session may not, so the solver limits its own pool with
:func:`one_blas_thread`.
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Callable, Iterator
from typing import Any, TypeVar

__all__ = ["one_blas_thread", "blas_libraries"]

_F = TypeVar("_F", bound=Callable[..., Any])
_LIBS: list[list[Any]] = []


def blas_libraries() -> list[Any]:
    """threadpoolctl's controllers of the loaded BLAS libraries (numpy's and scipy's), found once.

    Building a ``ThreadpoolController`` scans the process's libraries (1 ms of CPU time), which is
    why ``threadpool_limits`` is too dear to enter per solve; the scan is done on first use.
    """
    if not _LIBS:
        import scipy.linalg.blas  # noqa: F401  (scipy's own OpenBLAS must be loaded to be found)
        from threadpoolctl import ThreadpoolController

        _LIBS.append([lib for lib in ThreadpoolController().lib_controllers
                      if lib.user_api == "blas"])
    return _LIBS[0]


@contextlib.contextmanager
def _one_thread() -> Iterator[None]:
    raised = []
    for lib in blas_libraries():
        n = lib.get_num_threads()
        if n is not None and n > 1:
            lib.set_num_threads(1)
            raised.append((lib, n))
    try:
        yield
    finally:
        for lib, n in raised:
            lib.set_num_threads(n)


def one_blas_thread(fn: _F) -> _F:
    """Decorate ``fn`` to run with every BLAS pool at one thread, restored afterwards.

    Cheap when the pools already have one thread: it reads each pool's size (microseconds)
    and changes nothing. One thread gives the numbers of ``OPENBLAS_NUM_THREADS=1``, the
    setting of every run. The pool size is process-wide, so other threads calling BLAS
    during ``fn`` see the limit too.
    """
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with _one_thread():
            return fn(*args, **kwargs)
    return wrapper
