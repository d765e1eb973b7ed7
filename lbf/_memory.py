"""The process's malloc policy: keep freed memory for the next allocation (set by the ``lbf denoise`` command).

By default glibc serves every block above 32 MiB with its own mmap and unmaps it on free, so arrays that are
freed and allocated again (each tile's, each stage's within one image) are faulted in afresh by the kernel:
on this project's virtual machines about 0.7 s of system time per GiB of 4 KiB pages. With the policy on, a
4K ``lbf denoise`` faulted 0.3 M pages instead of 2.5 M (docs/benchmarks.md, "Tile size and malloc"). The
price is that the process holds its peak until it exits, which a command does anyway, so only the command's
own process turns it on (lbf.cli), never a library call. Light on purpose (no numpy, no numba): the CLI
imports it before it knows which method runs.
"""
from __future__ import annotations

import os

#: glibc's malloc option numbers (malloc.h)
_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4
_kept = False


def keep_freed_memory() -> bool:
    """Ask glibc's malloc to keep freed memory in this process: no mmap for large blocks, no trimming of the
    heap. Returns True when set (then :func:`freed_memory_kept` is True for the rest of the process).

    A no-op (False) off glibc, and when the user set glibc's malloc tunables
    (``GLIBC_TUNABLES=glibc.malloc....``): theirs win.
    """
    global _kept
    if "glibc.malloc." in os.environ.get("GLIBC_TUNABLES", ""):
        return False
    import ctypes

    try:
        libc = ctypes.CDLL(None)
        libc.gnu_get_libc_version  # glibc only: musl's mallopt ignores these options
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    _kept = bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, 2**31 - 1))
    return _kept


def freed_memory_kept() -> bool:
    """True once :func:`keep_freed_memory` succeeded in this process: freed arrays stay for reuse, so caches
    kept only to avoid fresh pages (lbf.features._workspace) can hand their memory back right away."""
    return _kept
