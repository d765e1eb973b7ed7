"""Reusable scratch memory for lbf.features.prepare_inputs.

Why: every fresh large numpy array is faulted in page by page by the kernel (on this project's virtual
machines up to ~0.2 ms per 2 MiB page), and glibc hands large freed arrays back to the system, so a
preprocessing call that allocated its ~1 GB of temporaries afresh spent 0.3-5 s of system time on
faults (docs/benchmarks.md, "Issue 13 at the end of the December round"). A :class:`Workspace` keeps
one flat float32 buffer per named slot and hands out C-contiguous (C, H, W) views of its start; a
later call of any size up to the slot's capacity reuses the pages.

The process-wide workspace is kept between calls only while it holds at most ``KEEP_BYTES``
(tiles of ``lbf denoise`` and 720p images fit; a 4K image preprocessed untiled returns its memory), and not
at all when the process's malloc keeps freed memory itself (lbf._memory, the ``lbf denoise`` command): the
next call then gets the same pages back from malloc, and in between the filter reuses them (at 720p its
47k page faults fall to under 1k).
"""
from __future__ import annotations

import threading
from contextlib import contextmanager
from typing import Iterator

import numpy as np

from lbf import _memory

#: The process-wide workspace is released after a call when it holds more than this.
KEEP_BYTES = 512 * 2**20


class Workspace:
    """Named float32 scratch slots; ``planar(slot, c, h, w)`` is a C-contiguous view of the slot's start.

    Two requests for the same slot share memory (the later one may overwrite the earlier): callers
    name slots by lifetime. A request larger than the slot's capacity replaces the slot.
    """

    def __init__(self) -> None:
        self._flat: dict[str, np.ndarray] = {}

    def planar(self, slot: str, c: int, h: int, w: int) -> np.ndarray:
        """(c, h, w) float32 view of slot ``slot`` (contents undefined)."""
        n = int(c) * int(h) * int(w)
        buf = self._flat.get(slot)
        if buf is None or buf.size < n:
            self._flat.pop(slot, None)  # drop the old one first: the peak holds one of them only
            buf = np.empty(max(n, 1), np.float32)
            self._flat[slot] = buf
        return buf[:n].reshape(int(c), int(h), int(w))

    @property
    def nbytes(self) -> int:
        return sum(b.nbytes for b in self._flat.values())

    def release(self) -> None:
        """Drop every slot (their memory goes back to the allocator)."""
        self._flat.clear()


_shared = Workspace()
_lock = threading.Lock()


@contextmanager
def borrowed() -> Iterator[Workspace]:
    """The process-wide workspace for one call (a private one when another thread holds it);
    released afterwards when it holds more than KEEP_BYTES, or whenever malloc keeps freed memory."""
    if not _lock.acquire(blocking=False):
        yield Workspace()
        return
    try:
        yield _shared
    finally:
        if _shared.nbytes > KEEP_BYTES or _memory.freed_memory_kept():
            _shared.release()
        _lock.release()


def release_workspace() -> None:
    """Free the process-wide workspace now (e.g. before a memory-hungry step of another kind)."""
    with _lock:
        _shared.release()
