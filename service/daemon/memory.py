"""The daemon's memory within its 300 MB with the compiled kernels (issue 29): fewer malloc arenas, and the
LLVM library's pages handed back once the kernels are loaded.

glibc gives each thread that allocates under contention its own arena (up to 8 per core), each keeping
its freed memory: the daemon's threads (the loop, the inspection, the state writer, the kernels'
warm-up, the camera) held ~40 MB more than with two (``limit_malloc_arenas``, as
``MALLOC_ARENA_MAX=2`` would; measured on the LED bundle, 322 -> 280 MiB).

Importing numba maps llvmlite's ``libllvmlite.so`` (~180 MB on x86_64) and touches ~95 MB of it: LLVM's
static set-up and, while the kernels compile or load from numba's cache, its code generator and linker.
The daemon imports numba first and hands back what the import touched (``import_numba_lean``), then lets
the kernels load.  Once they are loaded the daemon runs their machine code (anonymous memory) and never calls LLVM again
unless a new type signature has to be compiled.  Those pages are clean file pages, counted in the
daemon's RSS until the kernel needs the memory; ``release_library_pages`` asks for that now with
``madvise(MADV_PAGEOUT)`` (Linux 5.4), which only drops what can be read back from the file: if LLVM
is called again its pages fault back in from the disk, nothing changes but the time.  Pages that
another process maps too (a second Python with numba, on a development machine) are not paged out;
where a mapping holds no private copy at all (the library's code: ``Anonymous: 0 kB`` in smaps) the
daemon also lets go of its own mapping of them (``MADV_DONTNEED``: they stay in the page cache for the
other process, and fault back from it).  A mapping with private copies (relocated data) is only paged
out: dropping it would undo the relocations.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import logging
import os

log = logging.getLogger("pinspect")

MADV_DONTNEED, MADV_PAGEOUT = 4, 21  # <linux/mman.h>; Python's mmap module does not export PAGEOUT on every build
M_ARENA_MAX, M_MMAP_THRESHOLD, M_TRIM_THRESHOLD = -8, -3, -1  # <malloc.h>
BUILD_MMAP_THRESHOLD, HEAP_MMAP_THRESHOLD = 128 * 1024, 32 * 1024 * 1024  # bytes
MALLOC_ARENAS = 2
LLVM_LIBRARY = "libllvmlite"


def limit_malloc_arenas(arenas: int = MALLOC_ARENAS) -> bool:
    """At most ``arenas`` malloc arenas from now on (glibc's ``mallopt``); False where the C library has none
    (musl): its allocator has no per-thread arenas to limit."""
    mallopt = getattr(ctypes.CDLL(None), "mallopt", None)
    return bool(mallopt and mallopt(M_ARENA_MAX, arenas))


@contextlib.contextmanager
def freed_at_once():
    """Inside, every allocation over 128 KiB gets its own mapping, handed back to the kernel when freed (glibc's
    ``M_MMAP_THRESHOLD``); after, those up to 32 MiB come from the heap again (glibc's own ceiling, where its
    sliding threshold ends up in a daemon that ran cycles).  For an inspector's build: its temporaries, up to
    ~90 MiB with the largest bundle the caps allow, would otherwise stay in the heap, fragmented, in every
    later peak (a recipe change's: 269-290 MiB with, 233-249 MiB without, measured).  Not for cycles: a
    mapping per large array doubled their time here."""
    mallopt = getattr(ctypes.CDLL(None), "mallopt", None)
    if mallopt is None:  # musl: no such threshold
        yield
        return
    mallopt(M_MMAP_THRESHOLD, BUILD_MMAP_THRESHOLD)
    try:
        yield
    finally:
        mallopt(M_MMAP_THRESHOLD, HEAP_MMAP_THRESHOLD)
        mallopt(M_TRIM_THRESHOLD, 2 * HEAP_MMAP_THRESHOLD)  # as glibc's sliding rule keeps it


def trim_heap() -> bool:
    """Hand the heap's free pages back (glibc's ``malloc_trim``): an inspector's build frees most of what it
    allocates, and what glibc keeps counts in the RSS of every later peak (a recipe change's build on top of
    it: ~20 MiB measured).  False where the C library has none (musl returns freed memory by itself)."""
    trim = getattr(ctypes.CDLL(None), "malloc_trim", None)
    return bool(trim and trim(0))


def rss_kib(pid: int | str = "self") -> dict[str, int]:
    """VmRSS, VmHWM, RssAnon and RssFile of ``pid`` (kB), from /proc/PID/status."""
    out = {}
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            key, _, value = line.partition(":")
            if key in ("VmRSS", "VmHWM", "RssAnon", "RssFile"):
                out[key] = int(value.split()[0])
    return out


def _library_mappings(name: str) -> list[tuple[int, int, bool]]:
    """(start, end, holds private copies) of this process's read-only mappings of a file whose name contains
    ``name``, from /proc/self/smaps."""
    mappings, current = [], None
    with open("/proc/self/smaps") as f:
        for line in f:
            fields = line.split(maxsplit=5)
            if "-" in fields[0] and len(fields) >= 5:  # a mapping's header line: range, perms, offset, dev, inode[, path]
                current = None
                if len(fields) == 6 and name in os.path.basename(fields[5].strip()) and "w" not in fields[1]:
                    start, end = (int(x, 16) for x in fields[0].split("-"))
                    current = [start, end, False]
                    mappings.append(current)
            elif current is not None and fields[0] == "Anonymous:":
                current[2] = int(fields[1]) > 0
    return [tuple(m) for m in mappings]


def import_numba_lean() -> int | None:
    """Import numba (where installed) and hand back the LLVM pages its import touched, before the kernels load:
    LLVM's set-up and its code generator no longer count in one peak (~34 + ~48 MiB measured here; the peak
    of a start with the largest bundle the caps allow is the inspector, numba's own memory and these pages).
    The kB that went; None where numba is missing, its import failed (the kernels' warm-up retries it and
    says why) or the pages stay (``release_library_pages``)."""
    try:
        import numba  # noqa: F401
    except Exception:
        return None
    try:
        return release_library_pages()
    except OSError:  # /proc not readable (a sandbox): the pages stay, as without this
        return None


def release_library_pages(name: str = LLVM_LIBRARY) -> int | None:
    """Page out the read-only mappings of library ``name`` (and drop those without private copies); the kB of
    RSS that went (None: not mapped, or the kernel refused, which is logged once)."""
    mappings = _library_mappings(name)
    if not mappings:
        return None
    libc = ctypes.CDLL(None, use_errno=True)
    libc.madvise.argtypes = (ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int)
    before = rss_kib()["VmRSS"]
    for start, end, private in mappings:
        for advice in (MADV_PAGEOUT,) if private else (MADV_PAGEOUT, MADV_DONTNEED):
            if libc.madvise(start, end - start, advice) != 0:
                e = ctypes.get_errno()
                log.info("memory: %s's pages kept (madvise %d: %s%s)", name, advice, os.strerror(e),
                         ", Linux 5.4 or later needed" if e == errno.EINVAL else "")
                return None
    return before - rss_kib()["VmRSS"]
