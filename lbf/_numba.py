"""numba set-up shared by every kernel module: an on-disk cache that works for any install.

numba compiles each kernel on its first call (tens of seconds for the LBF pipeline) and, with
``cache=True``, stores the machine code. By default it writes ``__pycache__/*.nbi`` next to the
installed sources (falling back to ``~/.cache/numba`` when they are read-only).
:func:`configure_cache` points numba at one known per-user folder instead,
``$XDG_CACHE_HOME/lbf/numba`` (``~/.cache/lbf/numba``), unless the user set ``NUMBA_CACHE_DIR``;
it works for read-only installs and keeps site-packages clean. It is process-wide (numba has one
cache setting). ``lbf/__init__.py`` calls it, so it runs before any lbf module imports numba.

Kernel modules take ``njit`` from here (``from lbf._numba import njit``): numba's own decorator
with ``cache=True`` as the default, so a new kernel cannot forget it.

:func:`notify_first_compile` lets an entry point say once, on stderr, that a cold first call is
compiling and roughly for how long. :func:`preload_blas_module` spares the command's process the
``scipy.linalg`` import numba's first kernel load would do.
"""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path
from typing import Callable, TextIO

#: Rough wall seconds of a cold (empty cache) `lbf denoise --method M` at 128² on an idle 2-core machine
#: (docs/benchmarks.md, "First-call compile time"; lbf/cbf with the compile helper on the second core,
#: about 15 s without it); rpf: its compile part only (its warm run alone takes ~40 CPU s). Only used
#: in the notice.
COLD_SECONDS: dict[str, int] = {"lbf": 10, "lbf-select": 10, "cbf": 10, "sure": 3, "lwr": 15, "nlm": 3, "rpf": 5}


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/lbf/numba`` (``~/.cache/lbf/numba`` when XDG_CACHE_HOME is unset)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "lbf" / "numba"


def configure_cache() -> str | None:
    """Set NUMBA_CACHE_DIR to the user cache folder unless already set; return the folder in use.

    Leaves everything alone (returns None) when the folder cannot be created: numba then uses
    its own default. Safe to call more than once and after numba was imported.
    """
    given = os.environ.get("NUMBA_CACHE_DIR")
    if given:
        return given
    path = default_cache_dir()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    if not os.access(path, os.W_OK):
        return None
    os.environ["NUMBA_CACHE_DIR"] = str(path)
    config = sys.modules.get("numba.core.config")
    if config is not None and not getattr(config, "CACHE_DIR", ""):
        config.CACHE_DIR = str(path)  # numba was imported first and read the environment already
    return str(path)


def njit(*args, **kwargs):
    """numba.njit with ``cache=True`` unless given: ``@njit``, ``@njit(parallel=True)``, ``@njit(sig)``."""
    import numba

    kwargs.setdefault("cache", True)
    return numba.njit(*args, **kwargs)


def preload_blas_module() -> bool:
    """Put scipy's ``cython_blas`` extension module into ``sys.modules`` without importing ``scipy.linalg``.

    numba's first compile or cache load in a process imports ``numba.np.arraymath``, which checks that BLAS
    exists with ``import scipy.linalg.cython_blas``. That statement runs ``scipy.linalg``'s package import
    first (about 0.2 s on the benchmark machines, most of it scipy's array-API layer importing numpy.f2py,
    numpy.ma and numpy.testing), although no lbf kernel calls BLAS. Loaded on its own, the extension
    module takes a few milliseconds, the check finds it, and numba's BLAS support stays as it was
    (``np.dot`` in a kernel still resolves its functions from this module).

    Only for the ``lbf`` command's own process (lbf.cli): afterwards ``import scipy.linalg`` works as usual,
    but the attribute ``scipy.linalg.cython_blas`` is only set if scipy.linalg imports it itself, so an
    in-process caller's state is left alone. Returns True when the module was loaded here; False when it
    was already there, numba's check already ran, scipy is missing, or anything fails (then numba
    imports scipy.linalg as it would have).
    """
    name = "scipy.linalg.cython_blas"
    if name in sys.modules or "scipy.linalg" in sys.modules or "numba.np.arraymath" in sys.modules:
        return False
    try:
        import importlib.machinery
        import importlib.util

        scipy_spec = importlib.util.find_spec("scipy")
        if scipy_spec is None or not scipy_spec.submodule_search_locations:
            return False
        folder = Path(next(iter(scipy_spec.submodule_search_locations))) / "linalg"
        for suffix in importlib.machinery.EXTENSION_SUFFIXES:
            path = folder / ("cython_blas" + suffix)
            if path.is_file():
                break
        else:
            return False
        spec = importlib.util.spec_from_file_location(name, path)
        if spec is None or spec.loader is None:
            return False
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    except Exception:  # any failure: numba does its own import later, as without this function
        return False
    sys.modules[name] = module
    return True


_notified = False


def notify_first_compile(method: str | None, stream: TextIO | None = None,
                         say: Callable[[str], None] | None = None, helper: bool = True) -> object:
    """Print one line the first time this process compiles an lbf kernel (a cache miss).

    ``method`` picks the rough duration from COLD_SECONDS. A warm run (every kernel in the
    cache) prints nothing: numba raises the compile event only after a cache miss. With
    ``helper``, an empty cache for ``method`` (lbf, cbf), or that first miss, also starts
    lbf._compile_helper (LBF_COMPILE_HELPER; by default only when a core is idle): a second process
    compiling the pipeline's later kernels meanwhile. Returns the registered listener
    (``numba.core.event.unregister("numba:compile", it)`` removes it).
    """
    from numba.core import event

    seconds = COLD_SECONDS.get(method or "", max(COLD_SECONDS.values()))
    where = os.environ.get("NUMBA_CACHE_DIR") or "numba's default cache"

    def message() -> str:
        return (f"lbf: compiling numba kernels on first use (about {seconds} s, once; "
                f"cached in {where}; `lbf warmup` does this ahead of time)")

    class _Listener(event.Listener):
        def on_start(self, ev) -> None:
            global _notified
            disp = (ev.data or {}).get("dispatcher")
            mod = getattr(getattr(disp, "py_func", None), "__module__", "") or ""
            if _notified or not mod.startswith("lbf"):
                return
            _notified = True
            if helper:
                from lbf._compile_helper import start

                start(method)
            if say is not None:
                say(message())
            else:
                print(message(), file=stream if stream is not None else sys.stderr, flush=True)

        def on_end(self, ev) -> None:
            pass

    listener = _Listener()
    event.register("numba:compile", listener)
    if helper:
        from lbf._compile_helper import cache_is_cold, start

        if cache_is_cold(method):  # start it now rather than at the first compile, a second earlier
            start(method)
    return listener


class CompileTimer:
    """Context manager: seconds this process spends compiling kernels, and how many (outermost only)."""

    def __init__(self) -> None:
        self.seconds = 0.0
        self.kernels = 0
        self._depth = 0
        self._t0 = 0.0
        self._listener = None

    def __enter__(self) -> "CompileTimer":
        from numba.core import event

        timer = self

        class _Listener(event.Listener):
            def on_start(self, ev) -> None:
                if timer._depth == 0:
                    timer._t0 = time.perf_counter()
                timer._depth += 1

            def on_end(self, ev) -> None:
                timer._depth -= 1
                if timer._depth == 0:
                    timer.seconds += time.perf_counter() - timer._t0
                    timer.kernels += 1

        self._listener = _Listener()
        event.register("numba:compile", self._listener)
        return self

    def __exit__(self, *exc) -> None:
        from numba.core import event

        event.unregister("numba:compile", self._listener)
