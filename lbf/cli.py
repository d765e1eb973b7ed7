"""The ``lbf`` command: one subcommand per stage, each a thin ``main(argv) -> int``.

Subcommand modules are imported only when chosen, so ``lbf denoise`` never
imports torch or Mitsuba.
"""
from __future__ import annotations

import importlib
import importlib.util
import os
import sys

#: subcommand -> ("module:function", one-line description)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "datagen": ("lbf.datagen.datagen:main", "render a randomised procedural dataset (noisy buffers + references)"),
    "render": ("lbf.datagen.render_cli:main", "render a Mitsuba 3 XML scene into the lbf buffer format"),
    "train": ("lbf.train.cli:main", "train the LBF network through the differentiable filter"),
    "train-selector": ("lbf.train.selector:main", "train lbf-select's learned blend for a model (small, minutes)"),
    "export": ("lbf.export.cli:main", "export a trained run to ONNX with its feature standardisation"),
    "denoise": ("lbf.inference.cli:main", "denoise a buffer file with LBF (onnxruntime) or any baseline"),
    "evaluate": ("lbf.evaluate.cli:main", "compare methods on a test set: results.csv, report.html, figures"),
    "warmup": ("lbf.warmup:main", "compile and cache the numba kernels ahead of the first denoise"),
}

#: subcommand -> (what it needs the optional packages for, the packages): checked before its
#: module is imported, so a missing extra is one line naming it, not an ImportError traceback.
NEEDS: dict[str, tuple[str, tuple[str, ...]]] = {
    "datagen": ("rendering", ("mitsuba", "drjit")),
    "render": ("rendering", ("mitsuba", "drjit")),
    "train": ("training", ("torch",)),
    "train-selector": ("training", ("torch",)),
    "export": ("ONNX export", ("torch", "onnx")),
}

#: subcommands whose first run may compile numba kernels (they get the one-line notice)
_COMPILES = ("denoise", "evaluate", "train", "train-selector")

#: distributions `lbf --version` reports (distribution name, as printed)
VERSION_OF = (("mitsuba", "mitsuba"), ("drjit", "drjit"), ("torch", "torch"), ("onnxruntime", "onnxruntime"),
              ("numba", "numba"), ("OpenEXR", "OpenEXR"), ("pyoidn", "pyoidn"))


def _usage() -> str:
    lines = ["usage: lbf <command> [options]", "", "commands:"]
    lines += [f"  {name:<15} {desc}" for name, (_, desc) in SUBCOMMANDS.items()]
    lines += ["", "Run 'lbf <command> --help' for a command's options."]
    return "\n".join(lines)


def _installed(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):  # a blocked or half-imported module
        return False


def check_extras(purpose: str, modules: tuple[str, ...]) -> None:
    """Raise MissingExtraError (one line naming the extra) if one of ``modules`` is not installed.

    Looks the modules up without importing them (cheap), then lets lbf.errors.require word
    the error for the first missing one.
    """
    from lbf.errors import require

    for mod in modules:
        if not _installed(mod):
            require(mod, purpose)


def _option(argv: list[str], flag: str, default: str) -> str:
    """The value of ``flag`` in ``argv`` (``--flag V`` or ``--flag=V``), else ``default``."""
    for i, a in enumerate(argv):
        if a == flag and i + 1 < len(argv):
            return argv[i + 1]
        if a.startswith(flag + "="):
            return a.split("=", 1)[1]
    return default


def _runs_no_kernel(name: str, argv: list[str]) -> bool:
    """True for `lbf denoise --method M` with a method that compiles no numba kernel (numba stays unimported)."""
    if name != "denoise":
        return False
    from lbf.methods import DEFAULT_METHOD, NO_KERNEL_METHODS

    return _option(argv, "--method", DEFAULT_METHOD) in NO_KERNEL_METHODS


def _dist_version(dist: str) -> str:
    from importlib import metadata

    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "not installed"


def version_report() -> str:
    """lbf's version, the optional and core packages' versions, and the Mitsuba variant lbf would use.

    Reads package metadata only (nothing heavy is imported: no torch, no Mitsuba).
    """
    from lbf import __version__
    from lbf.datagen.mitsuba_setup import planned_variant

    lines = [f"lbf {__version__}"]
    lines += [f"  {label:<12} {_dist_version(dist)}" for dist, label in VERSION_OF]
    if _dist_version("mitsuba") == "not installed":
        lines.append("  mitsuba variant: none (mitsuba not installed)")
    else:
        lines.append(f"  mitsuba variant: {planned_variant()}")
    from lbf._numba import configure_cache

    lines.append(f"  numba cache: {configure_cache() or 'numba default (next to the sources)'}")
    return "\n".join(lines)


#: numpy's advice to back large arrays with transparent huge pages, off in lbf's commands unless the user set
#: it: on virtual machines whose memory the host takes back and hands out again on first touch (this
#: project's CI and benchmark machines), faulting in 2 MiB pages made a 720p `lbf denoise` 1.18x slower
#: (system time 1.0 -> 1.8 s; docs/benchmarks.md, "huge pages"). numpy reads it once, at import: this only
#: acts when numpy is not imported yet (a fresh `lbf` process; in-process callers keep their setting).
HUGEPAGE_ENV = "NUMPY_MADVISE_HUGEPAGE"


#: subcommands whose own process ends right after its work (end_process): skipping the interpreter's teardown
#: (freeing every module and the pipeline's arrays one object at a time) saves 0.2-0.3 s of a 720p denoise.
ENDS_WITHOUT_TEARDOWN = ("denoise",)

#: subcommands that free and allocate the same large arrays again and again (lbf denoise: one set per tile,
#: and per stage within one): they run with glibc's malloc keeping freed memory (lbf._memory).
KEEPS_FREED_MEMORY = ("denoise",)


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault(HUGEPAGE_ENV, "0")
    own_process = argv is None  # the `lbf` command itself, not an in-process caller
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    if argv[0] in ("--version", "-V"):
        print(version_report())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in SUBCOMMANDS:
        print(f"lbf: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module, func = SUBCOMMANDS[name][0].split(":")
    if own_process and name in KEEPS_FREED_MEMORY:
        from lbf import _memory

        _memory.keep_freed_memory()
    if own_process and name in _COMPILES:
        from lbf._numba import preload_blas_module

        preload_blas_module()
    from lbf.errors import run_cli

    def entry(rest_argv):
        if name in NEEDS:
            check_extras(*NEEDS[name])
        if name not in _COMPILES or any(a in ("-h", "--help") for a in rest_argv) or _runs_no_kernel(name, rest_argv):
            return getattr(importlib.import_module(module), func)(rest_argv)
        from numba.core import event

        from lbf._numba import notify_first_compile
        from lbf.methods import DEFAULT_METHOD

        listener = notify_first_compile(_option(rest_argv, "--method", DEFAULT_METHOD) if name == "denoise" else None)
        try:
            return getattr(importlib.import_module(module), func)(rest_argv)
        finally:  # one command, one listener: in-process callers (tests, scripts) must not collect them
            event.unregister("numba:compile", listener)

    code = run_cli(f"lbf {name}", entry, rest)
    if own_process and name in ENDS_WITHOUT_TEARDOWN:
        end_process(code)
    return code


def end_process(code: int) -> None:
    """End the process with exit status ``code`` now: run the atexit handlers, flush stdout and stderr, then
    ``os._exit``. What it skips is the interpreter's finalisation (module teardown, freeing each remaining object),
    which has nothing left to do once a command's output is renamed into place. A failed flush (a closed pipe)
    ends with status 120, as Python's own exit does."""
    import atexit

    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            code = code or 120
    os._exit(code)


if __name__ == "__main__":
    sys.exit(main())
