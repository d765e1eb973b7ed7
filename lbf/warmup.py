"""``lbf warmup``: compile and cache the numba kernels of the chosen methods ahead of first use.

Each method denoises a tiny synthetic buffer (lbf.synthetic) once, which compiles every kernel
it calls, with the argument types real inputs have, into numba's on-disk cache (see
lbf._numba). Later processes load the machine code instead of compiling: a cold first
``lbf denoise --method lbf`` spends tens of seconds compiling, a warm one none.

``--train-variants`` also compiles the training filter of those variants (forward and gradient,
on a tiny image), about a minute each: what the first ``lbf train`` would otherwise spend; it needs
torch. ``--train-dtypes float64`` adds the float64 copies the test suite's gradient checks use.
``--jobs N`` compiles in N processes at once (the compiler is single-threaded); numba writes each
cache entry to a temporary file and renames it, so parallel processes do not corrupt the cache.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Callable

from lbf.errors import UsageError

PROG = "lbf warmup"
#: Methods with numba kernels (noisy and oidn have none).
NUMBA_METHODS = ("lbf", "lbf-select", "cbf", "sure", "lwr", "nlm", "rpf", "amld", "rhf", "gem", "rdfc", "nfor")
_SIZE = 40   # pixels per side of the warm-up image
_TILE = 24   # lbf/cbf also run tiled, so the tiled path's kernels are cached too
TRAIN_VARIANTS = ("bilateral", "bilateral_color", "nlm")
TRAIN_DTYPES = ("float32", "float64")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--methods", nargs="*", default=list(NUMBA_METHODS), metavar="M",
                   help=f"methods to warm (default: all with numba kernels: {' '.join(NUMBA_METHODS)}; "
                        "`--methods` with none warms only the training filter)")
    p.add_argument("--train-variants", nargs="*", default=[], choices=TRAIN_VARIANTS, metavar="V",
                   help="also compile the training filter of these variants (needs torch; choose from "
                        f"{' '.join(TRAIN_VARIANTS)}; default: none)")
    p.add_argument("--train-dtypes", nargs="+", default=["float32"], choices=TRAIN_DTYPES, metavar="D",
                   help="dtypes of the training filter to compile (default: float32, what lbf train uses; "
                        "float64 is used by the test suite's gradient checks)")
    p.add_argument("-j", "--jobs", type=int, default=1, metavar="N",
                   help="compile in N processes at once (default: 1; the compiler uses one core)")
    p.add_argument("-q", "--quiet", action="store_true", help="print nothing on success")
    return p


def warm(method: str) -> tuple[float, float, int]:
    """Run ``method`` on a tiny synthetic input; return (seconds, of which compiling, kernels compiled)."""
    from lbf._numba import CompileTimer
    from lbf.methods import create_method, method_class
    from lbf.synthetic import synthetic_buffers

    t0 = time.perf_counter()
    cls = method_class(method)
    buffers, _ = synthetic_buffers(_SIZE, _SIZE, spp=8, seed=0, with_samples=bool(cls.needs_samples))
    tiles = (0, _TILE) if method in ("lbf", "lbf-select", "cbf") else (None,)
    with CompileTimer() as timer:
        for tile in tiles:
            den = create_method(method) if tile is None else create_method(method, tile=tile)
            den.denoise(buffers)
    return time.perf_counter() - t0, timer.seconds, timer.kernels


def warm_training(variant: str, dtype: str) -> tuple[float, float, int]:
    """Run the training filter of ``variant`` in ``dtype`` (forward with a gradient, then backward) on a
    tiny synthetic image; return (seconds, of which compiling, kernels compiled)."""
    try:
        import torch
    except ImportError as e:
        raise UsageError("--train-variants needs torch (install the project's [train] extra)") from e
    from lbf._numba import CompileTimer
    from lbf.features import prepare_inputs
    from lbf.filter import torch_filter
    from lbf.filter.config import FilterConfig
    from lbf.synthetic import synthetic_buffers

    t0 = time.perf_counter()
    buffers, _ = synthetic_buffers(_SIZE, _SIZE, spp=8, seed=0)
    cfg = FilterConfig(radius=4, variant=variant)
    tdt = getattr(torch, dtype)
    with CompileTimer() as timer:
        img = torch_filter.image_tensors(prepare_inputs(buffers), tdt)
        ys = torch.arange(0, _SIZE * _SIZE, 7) // _SIZE
        xs = torch.arange(0, _SIZE * _SIZE, 7) % _SIZE
        theta = torch.full((ys.shape[0], cfg.num_theta), 0.1, dtype=tdt, requires_grad=True)
        torch_filter.filter_pixels(img, ys, xs, theta, cfg).sum().backward()
    return time.perf_counter() - t0, timer.seconds, timer.kernels


def _units(args: argparse.Namespace) -> list[tuple[str, list[str], Callable[[], tuple[float, float, int]]]]:
    """The units of work, the long ones first (parallel jobs then finish together): (name, the arguments of
    this command that do only that unit, the call that does it here)."""
    units = [(f"train {v} {d}", ["--methods", "--train-variants", v, "--train-dtypes", d],
              lambda v=v, d=d: warm_training(v, d))
             for d in dict.fromkeys(args.train_dtypes) for v in dict.fromkeys(args.train_variants)]
    return units + [(m, ["--methods", m], lambda m=m: warm(m)) for m in dict.fromkeys(args.methods)]


def _work_items(args: argparse.Namespace) -> list[list[str]]:
    """One argument list of this command per unit of work (a training variant and dtype, or a method)."""
    return [argv for _, argv, _ in _units(args)]


def _run_parallel(items: list[list[str]], jobs: int, quiet: bool) -> int:
    """Each work item in its own ``lbf warmup`` process, ``jobs`` at a time; their reports in order."""

    def child(item: list[str]) -> subprocess.CompletedProcess:
        cmd = [sys.executable, "-m", "lbf", "warmup", *item] + (["-q"] if quiet else [])
        return subprocess.run(cmd, capture_output=True, text=True)

    t0 = time.perf_counter()
    failed = 0
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        for item, res in zip(items, pool.map(child, items)):
            # each child's own total line is left out: the summary below covers them
            sys.stderr.write("".join(line for line in res.stderr.splitlines(keepends=True)
                                       if not line.startswith(f"{PROG}: done in")))
            if res.returncode != 0:
                failed += 1
                print(f"{PROG}: {' '.join(item)} failed (exit {res.returncode})", file=sys.stderr)
    if not quiet:
        print(f"{PROG}: {len(items)} unit(s) in {jobs} processes, {time.perf_counter() - t0:.1f} s",
              file=sys.stderr)
    return 1 if failed else 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    unknown = [m for m in args.methods if m not in NUMBA_METHODS]
    if unknown:
        raise UsageError(f"--methods {' '.join(unknown)}: no numba kernels to warm; "
                         f"choose from {' '.join(NUMBA_METHODS)}")
    if args.jobs < 1:
        raise UsageError(f"--jobs {args.jobs}: must be at least 1")
    units = _units(args)
    if args.jobs > 1 and len(units) > 1:
        return _run_parallel([item for _, item, _ in units], args.jobs, args.quiet)
    from lbf._numba import configure_cache

    where = configure_cache() or "numba's default cache (next to the installed sources)"
    total = 0.0
    for name, _, run in units:
        dt, compiling, n = run()
        total += dt
        if not args.quiet:
            state = f"compiled {n} kernel(s) in {compiling:.1f} s" if n else "already cached"
            print(f"{PROG}: {name}: {state} ({dt:.1f} s)", file=sys.stderr, flush=True)
    if not args.quiet:
        print(f"{PROG}: done in {total:.1f} s; kernels cached in {where}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
