"""Run a serial numba kernel over a range of work items on a few Python threads.

Why not numba's ``parallel=True`` / ``prange``: the parfor passes multiply a kernel's first-call
compile time (the NL-means prefilter takes 12-14 s with them, 4 s without; docs/benchmarks.md,
"First-call compile time"). Instead, every kernel is a plain serial ``nogil=True`` njit function
``kernel(start, stop, *args)`` that processes work items ``[start, stop)`` (the tiles or rows its
prange used to iterate) and writes its results into arrays the caller allocated. :func:`run`
cuts the items into chunks and hands them to ``num_threads()`` threads (the calling thread is one
of them); the kernels release the GIL, so the threads run in parallel.

Each work item is computed by the same code whatever the chunking, and writes only its own
outputs, so results do not depend on the thread count (bit for bit).
"""
from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Sequence

_pool: ThreadPoolExecutor | None = None
_pool_size = 0
_lock = threading.Lock()
_threads: int | None = None
#: Chunks per thread: a few, so that uneven items (border tiles) still balance.
_CHUNKS_PER_THREAD = 4
_PREFIX = "lbf-kernel"


def num_threads() -> int:
    """Threads kernels run on: :func:`set_num_threads`'s value, else numba's setting (NUMBA_NUM_THREADS,
    or ``numba.set_num_threads`` when numba's own thread pool is running), at least 1."""
    if _threads is not None:
        return _threads
    import numba
    from numba.np.ufunc import parallel

    if parallel._is_initialized:  # its pool was started (and maybe resized): ask it
        return max(1, int(numba.get_num_threads()))
    return max(1, int(numba.config.NUMBA_NUM_THREADS))  # without starting numba's pool (~60 ms)


def set_num_threads(n: int | None) -> None:
    """Use ``n`` threads for lbf's kernels from now on (None: back to numba's setting)."""
    global _threads
    if n is not None and int(n) < 1:
        raise ValueError(f"thread count must be >= 1, got {n}")
    _threads = None if n is None else int(n)


def _executor(workers: int) -> ThreadPoolExecutor:
    global _pool, _pool_size
    with _lock:
        if _pool is None or _pool_size < workers:
            if _pool is not None:
                _pool.shutdown(wait=False)
            _pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix=_PREFIX)
            _pool_size = workers
        return _pool


def chunks(n: int, parts: int) -> list[tuple[int, int]]:
    """``[0, n)`` cut into ``min(n, parts)`` contiguous ranges of near-equal length, in order."""
    parts = max(1, min(n, parts))
    return [(n * i // parts, n * (i + 1) // parts) for i in range(parts)] if n > 0 else []


def _share(calls: list[tuple[Callable[..., None], int, int, tuple]], threads: int) -> None:
    """Make the calls ``kernel(start, stop, *args)`` on this thread and ``threads - 1`` pool threads, each
    taking the next call when it is free; raise the first error after every started call ended."""
    todo = iter(calls)  # next() on a list iterator is atomic under the GIL

    def work() -> None:
        for kernel, start, stop, args in todo:
            kernel(start, stop, *args)

    pool = _executor(threads - 1)
    futures = [pool.submit(work) for _ in range(threads - 1)]
    try:
        work()
    finally:
        errors = [f.exception() for f in futures]
    for e in errors:
        if e is not None:
            raise e


def _nested() -> bool:
    """True in one of the pool's threads: kernels nested in a kernel's call start no new tasks."""
    return threading.current_thread().name.startswith(_PREFIX)


def run(kernel: Callable[..., None], n_items: int, *args, threads: int | None = None) -> None:
    """Call ``kernel(start, stop, *args)`` for chunks covering items ``[0, n_items)``.

    One thread (or one item): a single call ``kernel(0, n_items, *args)`` on this thread. Else the
    chunks are shared by this thread and ``threads - 1`` pool threads, each taking the next chunk
    when it is free. An exception in any chunk is raised here (after every started chunk ended).
    """
    n = int(n_items)
    if n <= 0:
        return
    t = num_threads() if threads is None else max(1, int(threads))
    t = min(t, n)
    if t == 1 or _nested():
        kernel(0, n, *args)
        return
    _share([(kernel, start, stop, args) for start, stop in chunks(n, t * _CHUNKS_PER_THREAD)], t)


def run_many(tasks: Sequence[tuple[Callable[..., None], int, tuple]], threads: int | None = None) -> None:
    """:func:`run` for several kernels at once: ``tasks`` are ``(kernel, n_items, args)``; every task's items
    are cut into chunks (about ``2 · _CHUNKS_PER_THREAD`` per thread in all, in proportion to the tasks'
    sizes) and all chunks are shared by the threads in one go, so small tasks (one training image's 512
    pixels) neither wait for each other nor leave a thread idle at each task's end. Each item is computed
    as by :func:`run`, whatever the chunking (bit for bit). Errors as in :func:`run`.
    """
    tasks = [(kernel, int(n), tuple(args)) for kernel, n, args in tasks if int(n) > 0]
    if not tasks:
        return
    total = sum(n for _, n, _ in tasks)
    t = num_threads() if threads is None else max(1, int(threads))
    t = min(t, total)
    if t == 1 or _nested():
        for kernel, n, args in tasks:
            kernel(0, n, *args)
        return
    target = 2 * t * _CHUNKS_PER_THREAD
    _share([(kernel, start, stop, args) for kernel, n, args in tasks
            for start, stop in chunks(n, -(-target * n // total))], t)


__all__ = ["run", "run_many", "chunks", "num_threads", "set_num_threads"]
