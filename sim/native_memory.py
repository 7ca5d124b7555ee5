"""glibc's allocator, kept from hoarding what a long-running cell frees.

A kiosk loads a fresh SAPIEN world for every trial. Its scene, render buffers and PhysX state are freed with the old
world, but glibc keeps the freed pages in its heaps -- one heap ("arena") per thread that ever allocated, up to 8 a
core -- and each new world lands in a differently fragmented heap. Measured on this 2-core machine
(``bench.adversarial``'s soak, and a loop that builds and drops 80 worlds): the process grew about 0.5-0.6 MB a world
after its warm-up, and in steps of ~120 MB, with Python's own memory flat (tracemalloc). Two calls stop it:

- :func:`limit_arenas` caps the heaps (glibc's ``mallopt(M_ARENA_MAX)``, what ``MALLOC_ARENA_MAX`` sets), so the
  threads that come and go share a few heaps instead of each fragmenting its own;
- :func:`give_back` returns the free pages at the top and in the middle of every heap to the system
  (``malloc_trim(0)``), called once a world has been dropped.

Elsewhere (musl, macOS) both are no-ops: :data:`GLIBC` says which.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging

log = logging.getLogger(__name__)

M_ARENA_MAX = -8
"""glibc's mallopt parameter number for the arena cap (malloc.h)."""


def _libc() -> ctypes.CDLL | None:
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.mallopt.argtypes, libc.malloc_trim.argtypes = [ctypes.c_int, ctypes.c_int], [ctypes.c_size_t]
        return libc
    except (OSError, AttributeError):  # not glibc: no mallopt / malloc_trim
        return None


_LIBC = _libc()
GLIBC = _LIBC is not None
"""Whether this process runs on glibc (else the functions below do nothing)."""


def limit_arenas(arenas: int = 2) -> bool:
    """Cap glibc's heaps at ``arenas`` (>= 1) for every thread allocating from now on. Call it early, before the
    worker threads start: heaps made before stay. Returns whether glibc took it."""
    if arenas < 1:
        raise ValueError(f"limit_arenas needs at least 1 arena, got {arenas}")
    if _LIBC is None:
        return False
    ok = bool(_LIBC.mallopt(M_ARENA_MAX, arenas))
    if not ok:
        log.warning("glibc refused mallopt(M_ARENA_MAX, %d): memory may creep over a long kiosk run", arenas)
    return ok


def give_back() -> bool:
    """Return the free pages of every glibc heap to the system (after a world was dropped and collected).
    Returns whether any memory was released."""
    return bool(_LIBC.malloc_trim(0)) if _LIBC is not None else False
