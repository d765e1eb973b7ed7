"""Per-kernel numba compile seconds of one cold `denoise` (fresh, empty NUMBA_CACHE_DIR), in-process.

Runs ``create_method(METHOD).denoise`` on the synthetic 128x128 8-spp scene (seed 0) with a new
temporary cache folder, and records, from numba's "numba:compile" events, the thread CPU seconds of
each outermost compilation (a kernel's time includes the helpers and numpy implementations it
compiles first). Prints the denoise wall/CPU seconds, the total and each kernel above 0.15 s.
To compare with another checkout, run it with that checkout's ``lbf`` first on PYTHONPATH. Example:

    nice .venv/bin/python bench/bench_kernel_compile.py --method lbf --save out.npy
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--method", default="lbf")
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--save", default=None, help="write the denoised image here (.npy), to compare checkouts")
    args = p.parse_args(argv)
    os.environ["NUMBA_CACHE_DIR"] = tempfile.mkdtemp(prefix="lbf_compile_")
    os.environ["LBF_COMPILE_HELPER"] = "0"
    from numba.core import event

    import lbf
    from lbf.methods import create_method
    from lbf.synthetic import synthetic_buffers

    times: dict[str, float] = {}
    state = {"depth": 0, "t0": 0.0}

    class _Listener(event.Listener):
        def on_start(self, ev) -> None:
            if state["depth"] == 0:
                state["t0"] = time.thread_time()
            state["depth"] += 1

        def on_end(self, ev) -> None:
            state["depth"] -= 1
            if state["depth"] == 0:
                name = ev.data["dispatcher"].py_func.__name__
                times[name] = times.get(name, 0.0) + time.thread_time() - state["t0"]

    event.register("numba:compile", _Listener())
    buffers, _ = synthetic_buffers(args.size, args.size, spp=8, seed=0)
    wall, cpu = time.perf_counter(), time.process_time()
    out = create_method(args.method).denoise(buffers)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    print(f"{lbf.__file__}: {args.method} denoise wall {wall:.1f} s, CPU {cpu:.1f} s, compile "
          f"{sum(times.values()):.2f} s, load {os.getloadavg()[0]:.2f}")
    print("  " + " ".join(f"{k}={v:.2f}" for k, v in sorted(times.items(), key=lambda kv: -kv[1]) if v > 0.15))
    if args.save:
        import numpy as np

        np.save(args.save, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
