"""Process settings of the tools and the node: one BLAS thread, a malloc that keeps its memory.

Importing :mod:`busenergy_ros.tools` or :mod:`busenergy_ros.node` calls :func:`tune_process`
once; the core (a library) never does. Both settings only take what the user has not set:

- **One BLAS/OpenMP thread** (``OPENBLAS_NUM_THREADS``, ``OMP_NUM_THREADS``,
  ``MKL_NUM_THREADS`` = 1, the values Dask's nanny gives its workers). The tools and the node
  are single-threaded by design (the parallelism is Dask's worker processes; the node spins
  one executor) and their arrays are vectors, not matrices. Left alone, OpenBLAS starts a
  thread per core at ``import numpy``; measured on a whole ``replay`` of the bundled trip here
  (best of 8, alternating): 0.78 -> 0.61 CPU-s, 0.65 -> 0.61 s wall. It must happen before
  numpy is imported, so in the packages' ``__init__``; once numpy is loaded it changes nothing.
- **glibc malloc keeps up to 16 MiB** (``M_MMAP_THRESHOLD`` and ``M_TRIM_THRESHOLD``, through
  ``mallopt``, unless ``MALLOC_MMAP_THRESHOLD_`` / ``MALLOC_TRIM_THRESHOLD_`` are set). A
  36-minute trip's arrays are ~0.9 MB each, above glibc's initial 128 KiB mmap threshold, so
  each temporary is mapped, page-faulted in and unmapped again; the fleet's local workers get
  the same through their environment (:data:`MALLOC_ENV`), where it measured ~30 % of a job's
  CPU. On a whole ``replay``: 0.65 -> 0.62 s wall (with one BLAS thread: 0.61 -> 0.58).

A tool also calls :func:`freeze_startup_objects` once its modules are imported: the ~24 k
objects of numpy's and the package's modules live as long as the process, and without it every
full collection, the interpreter's at exit included, traverses them again (on a whole
``replay`` of the bundled trip: exit 34 -> 9 ms, ~30 ms of the command).
"""
from __future__ import annotations

import gc
import os
import sys

#: Thread counts of the numeric libraries (one per process).
THREAD_ENV = ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS')
#: Memory glibc keeps in the process instead of mapping and returning it [bytes].
MALLOC_KEEP_BYTES = 16 << 20
#: The same as environment variables (read by glibc at process start: for worker processes).
MALLOC_ENV = {'MALLOC_TRIM_THRESHOLD_': str(MALLOC_KEEP_BYTES),
              'MALLOC_MMAP_THRESHOLD_': str(MALLOC_KEEP_BYTES)}
#: ``mallopt`` parameter numbers (glibc ``malloc.h``) for the variables of :data:`MALLOC_ENV`.
_MALLOPT = {'MALLOC_TRIM_THRESHOLD_': -1, 'MALLOC_MMAP_THRESHOLD_': -3}

_done: dict[str, bool] | None = None
_frozen = False


def set_thread_env() -> None:
    """One BLAS/OpenMP thread where the environment does not say otherwise."""
    for name in THREAD_ENV:
        os.environ.setdefault(name, '1')


def tune_malloc() -> dict[str, bool]:
    """Apply :data:`MALLOC_ENV` to the running process through glibc's ``mallopt``.

    Returns:
        For each variable of :data:`MALLOC_ENV`: True if this call set it; False where the
        environment already sets it (glibc applied that at start), the C library is not glibc
        or ``mallopt`` refused.
    """
    result = dict.fromkeys(MALLOC_ENV, False)
    if not sys.platform.startswith('linux'):
        return result
    try:
        libc = os.confstr('CS_GNU_LIBC_VERSION') or ''
    except (ValueError, OSError):
        libc = ''
    if not libc.startswith('glibc'):
        return result
    import ctypes  # numpy imports it anyway
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return result
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    for name, param in _MALLOPT.items():
        if name not in os.environ:
            result[name] = mallopt(param, MALLOC_KEEP_BYTES) == 1
    return result


def tune_process() -> dict[str, bool]:
    """Both settings, once per process; returns what :func:`tune_malloc` did the first time."""
    global _done
    if _done is None:
        set_thread_env()
        _done = tune_malloc()
    return dict(_done)


def freeze_startup_objects() -> bool:
    """Move every object the collector tracks now into its permanent generation, once per process.

    For a tool, after its imports: module-level objects (functions, classes, their dicts) are
    never garbage, so later collections need not look at them again; objects made afterwards
    are collected as usual. Only the first call freezes (a process that runs tools in turn, a
    test session, keeps any garbage of later calls collectable).

    Returns:
        True if this call froze the objects.
    """
    global _frozen
    if _frozen:
        return False
    _frozen = True
    gc.freeze()
    return True


__all__ = ['MALLOC_ENV', 'MALLOC_KEEP_BYTES', 'THREAD_ENV', 'freeze_startup_objects',
           'set_thread_env', 'tune_malloc', 'tune_process']
