"""Speed and peak memory of the NLM and SURE baselines, against OIDN measured in the same run.

Each (method, size) runs in its own child process: the child loads the synthetic
8-spp buffers from an .npz written by the parent, compiles the numba kernels on a
32x32 input, then times ``denoise`` while a thread samples the resident set size
(/proc/self/statm, every 5 ms). Reported: seconds (best of --repeats), peak RSS and
the RSS added above the loaded input. Speed is given as a ratio to OIDN (same run).

Usage: nice python bench/bench_nlm_sure.py [--sizes 256x256 1280x720] [--methods nlm sure oidn]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # bench/ helpers, run as a script
from _memory import PeakRSS  # noqa: E402


def _save_input(path: Path, width: int, height: int, spp: int, seed: int) -> None:
    from lbf import channels as ch
    from lbf.synthetic import synthetic_buffers

    bufs, ref = synthetic_buffers(height, width, spp, seed=seed)
    arrays = {f"{f}.{s}": bufs[f].stat(s) for f in ch.PRIMARY_FEATURES for s in ch.STATS}
    np.savez(path, spp=np.int64(spp), reference=ref.mean, **arrays)


def _child(method: str, path: str, repeats: int) -> dict:
    from lbf.buffers import buffers_from_arrays
    from lbf.methods import create_method
    from lbf.metrics import relmse
    from lbf.synthetic import synthetic_buffers

    data = np.load(path)
    arrays = {k: data[k] for k in data.files if k not in ("spp", "reference")}
    bufs = buffers_from_arrays(arrays, int(data["spp"]))
    ref = data["reference"]
    den = create_method(method)
    den.denoise(synthetic_buffers(32, 32, 8, seed=1)[0])  # JIT / device warm-up, not timed
    times = []
    with PeakRSS(interval=0.005) as mem:
        for _ in range(repeats):
            t0 = time.perf_counter()
            out = den.denoise(bufs)
            times.append(time.perf_counter() - t0)
    return {"method": method, "seconds": min(times), "peak_rss_mb": mem.peak / 2**20,
            "extra_rss_mb": (mem.peak - mem.base) / 2**20, "input_rss_mb": mem.base / 2**20,
            "relmse_noisy": relmse(bufs.color, ref), "relmse": relmse(out, ref)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", nargs="+", default=["256x256", "1280x720"], help="WIDTHxHEIGHT list")
    ap.add_argument("--methods", nargs="+", default=["nlm", "sure", "oidn"], help="registry names; oidn is the peer")
    ap.add_argument("--spp", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=1, help="timed runs per method (best is reported)")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows to this JSON file")
    ap.add_argument("--child", nargs=2, metavar=("METHOD", "NPZ"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(_child(args.child[0], args.child[1], args.repeats)))
        return 0
    try:
        sizes = [tuple(int(v) for v in s.lower().split("x")) for s in args.sizes]
    except ValueError:
        print(f"error: --sizes must look like 256x256, got {args.sizes}", file=sys.stderr)
        return 2
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_nlm_sure_") as tmp:
        for w, h in sizes:
            path = Path(tmp) / f"in_{w}x{h}.npz"
            _save_input(path, w, h, args.spp, seed=0)
            for m in args.methods:
                proc = subprocess.run([sys.executable, __file__, "--repeats", str(args.repeats), "--child", m, str(path)],
                                      capture_output=True, text=True)
                if proc.returncode != 0:
                    print(f"{m} {w}x{h}: failed: {proc.stderr.strip().splitlines()[-1:]}", file=sys.stderr)
                    continue
                row = json.loads(proc.stdout.strip().splitlines()[-1])
                row["size"] = f"{w}x{h}"
                rows.append(row)
    peer = {r["size"]: r["seconds"] for r in rows if r["method"] == "oidn"}
    print(f"synthetic scene (lbf.synthetic), {args.spp} spp; relMSE eps=0.01, no border crop; "
          f"seconds = best of {args.repeats}, after JIT warm-up")
    print(f"{'size':>9} {'method':>6} {'seconds':>9} {'x oidn':>8} {'peak MB':>8} {'extra MB':>9} {'relMSE in':>10} {'relMSE out':>10}")
    for r in rows:
        ratio = r["seconds"] / peer[r["size"]] if r["size"] in peer else float("nan")
        r["ratio_to_oidn"] = ratio
        print(f"{r['size']:>9} {r['method']:>6} {r['seconds']:9.2f} {ratio:8.1f} {r['peak_rss_mb']:8.0f} "
              f"{r['extra_rss_mb']:9.0f} {r['relmse_noisy']:10.4f} {r['relmse']:10.4f}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
