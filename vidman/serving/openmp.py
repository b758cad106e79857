"""Free a thread's OpenMP worker threads, so the server's inference thread is the only thread with any.

torch runs its CPU ops' intra-op parallel regions with OpenMP (libgomp in the Linux pip wheels).
Every thread that starts a parallel region becomes the master of a pool of its own worker threads,
which it keeps for its whole life. libgomp counts the workers of every pool, and once the process
has more of them than CPUs it stops letting idle workers spin between regions (its spin count drops
from about 300000 to 100): each parallel region of a predict call then puts its workers to sleep and
wakes them through the kernel. A policy built (or run) on the main thread leaves the main thread such
a pool, so inference in the server's worker thread ran 1.5x to 3.3x slower than the same call on the
main thread (tiny preset, 2 CPUs: ~1750 context switches per call against ~0 in perf; issue 25).

``release_thread_pool()`` frees the calling thread's pool (OpenMP 5.0 ``omp_pause_resource_all``,
soft: the thread's next parallel region starts new workers). The server calls it on each thread that
hands work over and does no torch work itself; a thread that goes on running torch beside the
server gets a new pool, and the two then slow each other down again.

Spin-waiting pays while the CPUs are free. Where other processes keep them busy, a spinning worker
holds a CPU its partner needs, and the call gets slower than with the throttled pools (tiny preset on
2 shared CPUs at load 3 to 6: p50 110 to 290 ms spinning, in-process and served alike, against 57 to
94 ms throttled; 62 ms with one torch thread). There, OMP_NUM_THREADS=1 in the server's environment
is the setting to try; this module only makes served inference match the in-process call.
"""

from __future__ import annotations

import ctypes
import os

OMP_PAUSE_SOFT = 1  # omp_pause_resource_t: free the threads, keep the runtime initialised
_RUNTIMES = ("libgomp", "libomp", "libiomp5")  # GNU (torch's Linux wheels), LLVM (macOS), Intel
_pause_fns: list | None = None  # omp_pause_resource_all of each OpenMP runtime loaded


def _loaded_runtimes() -> list[str]:
    """Paths of the OpenMP runtimes this process has loaded (Linux: /proc/self/maps)."""
    try:
        with open("/proc/self/maps") as f:
            paths = {p[5].strip() for line in f if len(p := line.split(maxsplit=5)) == 6}
    except OSError:
        return []
    return sorted(p for p in paths if os.path.basename(p).startswith(_RUNTIMES) and ".so" in p)


def _find_pause_fns() -> list:
    fns = []
    for path in _loaded_runtimes():
        try:  # RTLD_NOLOAD: the copy already loaded (a second copy would have its own, empty pools)
            lib = ctypes.CDLL(path, mode=os.RTLD_NOLOAD | os.RTLD_LAZY)
        except OSError:
            continue
        if hasattr(lib, "omp_pause_resource_all"):
            fns.append(lib.omp_pause_resource_all)
    if not fns:  # no /proc (macOS): whatever the process's global symbols provide
        try:
            fn = ctypes.CDLL(None).omp_pause_resource_all
            fns.append(fn)
        except (AttributeError, OSError):
            pass
    for fn in fns:
        fn.argtypes, fn.restype = [ctypes.c_int], ctypes.c_int
    return fns


def release_thread_pool() -> bool:
    """Free the calling thread's OpenMP worker threads. True where a runtime did; False where no
    OpenMP runtime is loaded (nothing to free) or it refused (called inside a parallel region)."""
    global _pause_fns
    if _pause_fns is None:
        fns = _find_pause_fns()
        if not fns:  # torch may not be imported yet: look again next time
            return False
        _pause_fns = fns
    return all([fn(OMP_PAUSE_SOFT) == 0 for fn in _pause_fns])
