"""`prepare_inputs` called several times in one process: wall, user, system time and minor page faults per call.

Why: at 720p the same call took 1.5-4.5 s wall with steady user time; the rest was the kernel faulting in fresh
pages for the call's temporaries (docs/benchmarks.md, "Issue 13 at the end of the December round"). This bench
shows per call: wall (time.perf_counter), user and system CPU seconds and minor faults (resource.getrusage of the
process, all threads), and the process's peak RSS at the end.

Workloads (--work):
- ``whole``: prepare_inputs on the whole synthetic image, --calls times;
- ``tiles``: the padded tiles `lbf denoise` would hand prepare_inputs (DEFAULT_TILE, the LBF pipeline's halo, as
  lbf.inference.tiling makes them, views of the input), all tiles once per "call".

``--baseline DIR`` (DIR holding an older ``lbf`` package, e.g. ``git archive HEAD lbf | tar -x -C DIR``) runs
old and new code alternately in child processes (--rounds times), and checks that both gave bit-identical outputs
(SHA-256 over every output array).

Usage: nice python bench/bench_prepare_calls.py [--size 1280x720] [--calls 4] [--work whole|tiles]
       nice python bench/bench_prepare_calls.py --baseline /tmp/old --rounds 2
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path


def _usage() -> tuple[float, float, float, int]:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return time.perf_counter(), r.ru_utime, r.ru_stime, r.ru_minflt


def _digest(fi, h) -> None:
    for name in ("color", "color_var", "features", "feature_var", "secondary"):
        a = getattr(fi, name)
        h.update(name.encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())


def _child(width: int, height: int, calls: int, work: str) -> dict:
    import numpy as np  # noqa: F401

    import lbf
    from lbf.features import PREPROCESS_HALO, prepare_inputs
    from lbf.inference.tiling import DEFAULT_TILE, crop_view, tile_grid
    from lbf.synthetic import synthetic_buffers

    buffers, _ = synthetic_buffers(height, width, 8, seed=0)
    prepare_inputs(synthetic_buffers(64, 64, 8, seed=1)[0])  # numba cache load, not timed
    if work == "tiles":
        # the LBF pipeline's halo: preprocessing + filter radius 27 + output spikes 1, rounded up to 64 by tile_grid
        grid = tile_grid(height, width, DEFAULT_TILE, PREPROCESS_HALO + 27 + 1, align=64)
        inputs = [crop_view(buffers, t.py0, t.py1, t.px0, t.px1) for t in grid]
    else:
        inputs = [buffers]
    rows, digest = [], None
    for _ in range(calls):
        h = hashlib.sha256()
        row = [0.0, 0.0, 0.0, 0]
        for b in inputs:
            w0, u0, s0, f0 = _usage()
            fi = prepare_inputs(b)
            w1, u1, s1, f1 = _usage()
            for i, d in enumerate((w1 - w0, u1 - u0, s1 - s0, f1 - f0)):
                row[i] += d
            _digest(fi, h)  # not timed
            del fi
        rows.append(row)
        digest = h.hexdigest()
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"lbf": str(Path(lbf.__file__).parent), "calls": rows, "digest": digest, "peak_rss_mib": peak_mib,
            "tiles": len(inputs)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--size", default="1280x720", help="WIDTHxHEIGHT of the synthetic 8-spp input (default 1280x720)")
    p.add_argument("--calls", type=int, default=4, help="calls per process (default 4)")
    p.add_argument("--work", default="whole", choices=["whole", "tiles"], help="whole image or lbf denoise's tiles")
    p.add_argument("--baseline", help="directory with an older lbf package: old and new alternately")
    p.add_argument("--rounds", type=int, default=2, help="old/new alternations with --baseline (default 2)")
    p.add_argument("--json", help="also write the results to this JSON file")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    width, height = (int(v) for v in args.size.lower().split("x"))
    if args.child:
        print(json.dumps(_child(width, height, args.calls, args.work)))
        return 0
    here = Path(__file__).resolve()
    new_root = str(here.parent.parent)
    roots = [("new", new_root)]
    if args.baseline:
        roots = [("old", str(Path(args.baseline).resolve())), ("new", new_root)]
    cmd = [sys.executable, str(here), "--child", "--size", args.size, "--calls", str(args.calls),
           "--work", args.work]
    results: dict[str, list] = {}
    loads = [os.getloadavg()[0]]
    for _ in range(args.rounds if args.baseline else 1):
        for name, root in roots:
            env = {**os.environ, "PYTHONPATH": root + os.pathsep + os.environ.get("PYTHONPATH", "")}
            out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout
            res = json.loads(out.strip().splitlines()[-1])
            if not res["lbf"].startswith(root):
                raise RuntimeError(f"the {name} child imported lbf from {res['lbf']}, not {root}")
            results.setdefault(name, []).append(res)
            loads.append(os.getloadavg()[0])
    print(f"{args.size}, 8 spp, work {args.work} ({results['new'][0]['tiles']} prepare_inputs per call), "
          f"1-min load average {min(loads):.2f}-{max(loads):.2f}")
    print(f"{'code':4s} {'round':>5s} {'call':>4s} {'wall s':>7s} {'user s':>7s} {'sys s':>7s} {'minflt':>8s}")
    for name, runs in results.items():
        for i, res in enumerate(runs):
            for j, (w, u, s, f) in enumerate(res["calls"]):
                print(f"{name:4s} {i:5d} {j:4d} {w:7.3f} {u:7.3f} {s:7.3f} {f:8d}")
            print(f"{name:4s} {i:5d} peak RSS {res['peak_rss_mib']:.0f} MiB, digest {res['digest'][:16]}")
    digests = {r["digest"] for runs in results.values() for r in runs}
    same = len(digests) == 1
    print("outputs bit-identical across all children:", same)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"size": args.size, "work": args.work, "load": [min(loads), max(loads)], "results": results,
                       "identical": same}, f, indent=1)
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
