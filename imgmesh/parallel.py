"""Threads of one mesh: how many compiled kernels may use, and the cores there are.

The compiled kernels that work on independent elements (``parallel=True`` with ``prange``:
the image oracle's label queries and bisections, the circumspheres, the volume calibration)
run on numba's thread pool. :func:`limited_threads` sets its size for a block of code and puts
the previous size back afterwards (numba's setting is per calling thread, so that meshes run
side by side in threads of one process, as dask workers do, each keep their own). Every such
kernel writes each element from one iteration only and reduces nothing across iterations, so
its results are identical whatever the number of threads.
"""
from __future__ import annotations

import contextlib
import numbers
import os

from oracles.base import worth_threads  # (one dispatch predicate for both packages)

from .errors import MeshingError

__all__ = ["DEFAULT_THREADS", "available_cores", "check_threads", "limited_threads", "max_threads", "worth_threads"]

#: Threads of one mesh unless told otherwise (``imgmesh.mesh(threads=None)``, ``imgmesh mesh``
#: without ``--threads``). Measured on the 2-core machine (2 mm head, refinement): 2 threads
#: give no speed-up (warm 7.6 s against 6.5 s with 1; the refinement loop is serial and the
#: parallel kernels are a few percent of the time) and their compilation adds about 30 s to
#: the first run (115.5 s against 85.6 s with an empty numba cache), so one mesh is serial by
#: default and the parallel kernels are there on request.
DEFAULT_THREADS = 1


def available_cores() -> int:
    """The number of cores this process may run on (its CPU affinity where known)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def max_threads() -> int:
    """The largest thread count numba's pool has (``NUMBA_NUM_THREADS``, by default the cores)."""
    import numba

    return int(numba.config.NUMBA_NUM_THREADS)


def check_threads(threads, name: str = "threads") -> int | None:
    """``threads`` checked: None, or an integer from 1 to :func:`max_threads`.

    Raises
    ------
    MeshingError
        Naming ``name`` and the value.
    """
    if threads is None:
        return None
    top = max_threads()
    if isinstance(threads, bool) or not isinstance(threads, numbers.Integral) or not 1 <= threads <= top:
        raise MeshingError(f"{name} must be an integer from 1 to {top} (the threads numba has), got {threads!r}")
    return int(threads)


@contextlib.contextmanager
def limited_threads(threads: int | None):
    """Run the block with ``threads`` numba threads (None: leave the current setting).

    Parameters
    ----------
    threads : int or None
        Checked by :func:`check_threads`.
    """
    threads = check_threads(threads)
    if threads is None:
        yield
        return
    import numba

    previous = numba.get_num_threads()
    numba.set_num_threads(threads)
    try:
        yield
    finally:
        numba.set_num_threads(previous)
